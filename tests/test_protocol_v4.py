"""Wire version 4: the Profile carries the exposure of its frames (``exposure_us``, ``gain``)."""

from __future__ import annotations

import dataclasses
import math
import struct

import numpy as np
import pytest

from triscan.protocol import DecodeError, FieldError, Profile, decode, encode
from triscan.protocol.codec import PROFILE_FIXED_SIZE, PROFILE_FLAG_EXPOSURE
from triscan.protocol.samples import random_profile


@pytest.fixture
def profile() -> Profile:
    return dataclasses.replace(random_profile(np.random.default_rng(3), 64), exposure_us=66_666.5, gain=2.0)


def _patch(data: bytes, offset: int, fmt: str, value: object) -> bytes:
    buf = bytearray(data)
    struct.pack_into(fmt, buf, offset, value)
    return bytes(buf)


def _decode_error(data: bytes) -> DecodeError:
    with pytest.raises(DecodeError) as info:
        decode(data)
    return info.value


def test_exposure_round_trips_at_its_offsets(profile: Profile) -> None:
    data = encode(profile)
    assert data[4] == 4 and data[439] == 0x01 | PROFILE_FLAG_EXPOSURE
    assert struct.unpack_from("<2d", data, 440) == (66_666.5, 2.0)
    out = decode(data)
    assert out == profile and out.has_exposure and (out.exposure_us, out.gain) == (66_666.5, 2.0)
    assert len(data) == PROFILE_FIXED_SIZE + 14 * 64 + len("r1") + len(profile.calibration_id)


def test_a_profile_without_exposure_writes_zeros_and_no_flag(profile: Profile) -> None:
    bare = dataclasses.replace(profile, exposure_us=None, gain=None)
    data = encode(bare)
    assert data[439] == 0x01 and data[440:456] == bytes(16)
    out = decode(data)
    assert out == bare and not out.has_exposure and out.exposure_us is None and out.gain is None


def test_exposure_bytes_without_the_flag_are_refused(profile: Profile) -> None:
    data = encode(dataclasses.replace(profile, exposure_us=None, gain=None))
    err = _decode_error(_patch(data, 440, "<d", 100.0))
    assert err.field == "exposure_us" and "bit 1" in err.reason


@pytest.mark.parametrize(
    ("offset", "value", "field"),
    [(440, math.nan, "exposure_us"), (440, 0.0, "exposure_us"), (440, -5.0, "exposure_us"),
     (440, 2e7, "exposure_us"), (448, math.inf, "gain"), (448, 0.0, "gain"), (448, 1e4, "gain")],
)  # fmt: skip
def test_present_exposure_is_checked(profile: Profile, offset: int, value: float, field: str) -> None:
    assert _decode_error(_patch(encode(profile), offset, "<d", value)).field == field


@pytest.mark.parametrize(
    ("change", "field", "match"),
    [({"gain": None}, "gain", "both exposure_us and gain"), ({"exposure_us": None}, "exposure_us", "both"),
     ({"exposure_us": 0.0}, "exposure_us", "> 0"), ({"exposure_us": math.nan}, "exposure_us", "finite"),
     ({"gain": -1.0}, "gain", r"\[0, 1000\]"), ({"exposure_us": True}, "exposure_us", "bool")],
)  # fmt: skip
def test_exposure_construction_rejects(profile: Profile, change: dict[str, object], field: str, match: str) -> None:
    with pytest.raises(FieldError, match=match) as info:
        dataclasses.replace(profile, **change)
    assert info.value.field == field


def test_integer_exposures_are_normalised_to_float(profile: Profile) -> None:
    p = dataclasses.replace(profile, exposure_us=500, gain=1)
    assert isinstance(p.exposure_us, float) and isinstance(p.gain, float)
    assert decode(encode(p)) == p
