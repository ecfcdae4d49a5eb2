"""An export as one payload: the files ``Fuser.export`` writes, in a zip archive, and back.

Over Zenoh the service's ``fusion/export`` returns the files rather than writing them at a
path the caller names (a request used to make the service — often root — create any folder
and write there). ``triscan-fusion export`` and the demo unpack the archive where they run.
Only plain file names are packed and unpacked: a member with a directory part, ``..`` or an
absolute path is refused, so an archive cannot write outside its folder.
"""

from __future__ import annotations

import io
import zipfile
from collections.abc import Mapping
from pathlib import Path

from triscan.protocol.atomic import atomic_write
from triscan.protocol.errors import TriscanError

#: the archive's own index: kind → file name (``ply`` → ``fused.ply``)
INDEX = "index.txt"


class BundleError(TriscanError):
    """A payload that is not an export archive, or holds a member that is no plain file name."""


def pack(paths: Mapping[str, Path]) -> bytes:
    """The files of an export (kind → path, as ``Fuser.export`` returns) as one zip archive."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as z:
        index = []
        for kind, path in paths.items():
            path = Path(path)
            z.write(path, arcname=path.name)
            index.append(f"{kind}\t{path.name}")
        z.writestr(INDEX, "\n".join(index) + "\n")
    return buf.getvalue()


def unpack(data: bytes, out_dir: Path) -> dict[str, Path]:
    """Write the archive's files into ``out_dir`` (each whole or not at all); kind → path.

    Raises
    ------
    BundleError
        Not a zip archive, no index, or a member name with a directory part.
    """
    try:
        z = zipfile.ZipFile(io.BytesIO(data))
    except zipfile.BadZipFile as exc:
        raise BundleError(f"the export reply is not a zip archive ({exc})") from None
    with z:
        names = z.namelist()
        for name in names:
            if name != Path(name).name or name in ("", ".", "..") or "\\" in name:
                raise BundleError(f"the export archive holds {name!r}: only plain file names are accepted")
        if INDEX not in names:
            raise BundleError("the export archive has no index")
        kinds = {}
        for line in z.read(INDEX).decode(errors="replace").splitlines():
            kind, _, name = line.partition("\t")
            if name not in names or name == INDEX:
                raise BundleError(f"the export archive's index names {name!r}, which it does not hold")
            kinds[kind] = name
        out_dir = Path(out_dir)
        paths = {}
        for kind, name in kinds.items():
            with atomic_write(out_dir / name) as f:
                f.write(z.read(name))
            paths[kind] = out_dir / name
    return paths
