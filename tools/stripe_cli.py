"""``triscan-stripe``: run the stripe extractor on a real ON/OFF image pair, or on ON alone.

Users debug their cameras with it: it prints what the extractor found (or, with ``--json``,
one sub-pixel centre per column, or per row for a vertical line, ``null`` where no line),
and ``--overlay`` draws the centres on the ON image. Without an OFF image (or with an
all-black one) the line is found in the ON frame alone (``--signal``, :mod:`triscan.agent.stripe_signal`).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from pathlib import Path

import cv2
import numpy as np

from triscan.agent.stripe import CHANNELS, METHODS, Stripe, StripeConfig, extract_stripe
from triscan.agent.stripe_signal import BACKGROUNDS, SIGNALS, resolve_modes
from triscan.protocol.cli import add_log_level, configure_logging, examples

log = logging.getLogger(__name__)

#: BGR colours of the overlay, cycled per segment
_COLOURS = ((0, 255, 0), (255, 255, 0), (255, 0, 255), (0, 255, 255))


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


def _read(path: str) -> np.ndarray:
    p = Path(path)
    if not p.is_file():
        raise CliError(f"no such file: {path}")
    image = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise CliError(f"cannot read an image from {path}")
    if image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    return image


def draw_overlay(on: np.ndarray, stripe: Stripe) -> np.ndarray:
    """The ON frame with the found centres drawn on it.

    Parameters
    ----------
    on : np.ndarray
        (H, W) or (H, W, 3) uint8/uint16 frame, grey levels.
    stripe : Stripe
        What :func:`extract_stripe` found in it.

    Returns
    -------
    np.ndarray
        (H, W, 3) uint8 BGR image; each segment in its own colour, one dot per centre.
    """
    img = on
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    out = np.ascontiguousarray(img.copy())
    pts = stripe.points()  # (N, 2) u, v
    labels = stripe.labels[stripe.valid]
    for (u, v), lab in zip(pts, labels, strict=True):
        centre = (round(u), round(v))
        cv2.circle(out, centre, 1, _COLOURS[int(lab) % len(_COLOURS)], -1)
    return out


def _summary(stripe: Stripe, config: StripeConfig, off: np.ndarray | None) -> str:
    w, h = stripe.image_size
    n = stripe.centers.size
    found = int(stripe.valid.sum())
    widths = stripe.width_px[stripe.valid]
    mode, background = resolve_modes(config.signal, config.background, off)
    lines = [
        f"image {w}x{h} px, one centre per {'row' if config.vertical else 'column'} "
        f"({stripe.axis})",
        f"signal {mode}" + (" (ON only)" if mode == "contrast" else " (ON - OFF)")
        + f", background {background}",
        f"line found in {found}/{n} {stripe.axis} in {stripe.n_segments} segments",
        f"threshold {stripe.threshold:.1f} grey levels"
        + (f" (auto, noise sigma {stripe.noise_sigma:.2f})" if config.threshold is None else ""),
        f"saturated {int(stripe.saturated[stripe.valid].sum())} of the found {stripe.axis}",
    ]
    if found:
        lines.append(
            f"width median {np.median(widths):.2f} px, range {widths.min():.2f}..{widths.max():.2f} px"
        )
    for k, seg in enumerate(stripe.segments()):
        c = stripe.centers[seg]
        lines.append(
            f"  segment {k}: {stripe.axis} {seg.start}..{seg.stop - 1}, "
            f"centre {np.nanmin(c):.2f}..{np.nanmax(c):.2f} px"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``triscan-stripe``; returns the exit status (2 on a user error)."""
    parser = argparse.ArgumentParser(
        prog="triscan-stripe",
        description="Find the laser line in a laser-ON / laser-OFF image pair, or in the ON "
        "image alone: one sub-pixel centre (px) per image column, or per row with --vertical.",
    )
    parser.add_argument("on", help="image with the laser ON (PNG, JPEG, ...)")
    parser.add_argument(
        "off", nargs="?", default=None,
        help="image with the laser OFF, same size; omitted or all black: ON only",
    )
    parser.add_argument("--vertical", action="store_true", help="the line runs vertically")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--overlay", metavar="OUT.png", help="write the ON image with the centres")
    parser.add_argument(
        "--channel", choices=sorted(CHANNELS), default="red",
        help="colour channel of colour images (default red; grey = luma)",
    )
    parser.add_argument(
        "--method", choices=METHODS, default=StripeConfig.method,
        help=f"sub-pixel estimator (default {StripeConfig.method})",
    )
    parser.add_argument(
        "--threshold", type=float, default=None,
        help="peak threshold in grey levels (default: automatic from the image noise)",
    )
    parser.add_argument(
        "--max-width-px", type=float, default=StripeConfig.max_width_px,
        help=f"widest accepted stripe, px (default {StripeConfig.max_width_px:g})",
    )
    parser.add_argument(
        "--signal", choices=SIGNALS, default=StripeConfig.signal,
        help="line signal: difference = ON - OFF, contrast = ON only (laser colour against the "
        "other channels, white saturated core inside a laser-coloured halo); auto (default) "
        "= contrast when OFF is omitted or all black",
    )
    parser.add_argument(
        "--background", choices=BACKGROUNDS, default=StripeConfig.background,
        help="opening = remove ambient light and glow broader than the line along the profile; "
        "auto (default) = opening for the contrast signal only",
    )
    parser.add_argument(
        "--along-sigma-px", type=float, default=StripeConfig.along_sigma_px,
        help="smoothing along the line of the contrast signal, px "
        f"(default {StripeConfig.along_sigma_px:g}; 0 = off)",
    )
    add_log_level(parser, "WARNING")
    examples(parser, "triscan-stripe on.png off.png --overlay centres.png", "triscan-stripe on.png --json")
    args = parser.parse_args(argv)
    configure_logging(args.log_level, "%(levelname)s %(name)s: %(message)s")
    try:
        config = StripeConfig(
            channel=args.channel, vertical=args.vertical, method=args.method,
            threshold=args.threshold, max_width_px=args.max_width_px,
            signal=args.signal, background=args.background, along_sigma_px=args.along_sigma_px,
        )
        on = _read(args.on)
        off = None if args.off is None else _read(args.off)
        stripe = extract_stripe(on, off, config)
        if args.overlay:
            if not cv2.imwrite(args.overlay, draw_overlay(on, stripe)):
                raise CliError(f"cannot write the overlay to {args.overlay}")
    except (CliError, ValueError) as exc:
        print(f"triscan-stripe: {exc}", file=sys.stderr)
        return 2
    if args.json:
        w, h = stripe.image_size
        centers = [None if math.isnan(c) else round(float(c), 4) for c in stripe.centers]
        print(json.dumps({"width": w, "height": h, "axis": stripe.axis, "centers": centers}))
    else:
        print(_summary(stripe, config, off))
        if args.overlay:
            print(f"overlay written to {args.overlay}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
