"""Content digests: written beside every file a result is computed from, verified
whenever it is read.

    write_digest(path)
        # path + ".sha256" beside it: "<sha256 hex>  <file name>" (sha256sum's format)
    verify(path)            # DigestError naming the file when its bytes differ from its digest

Checkpoints (fdl.checkpoints), target shards (fdl.targets.extract) and exported students
(fdl.deploy.onnx_student) get one when they are written, after the file itself is complete, so a
digest never describes half a file; a flipped bit, a truncated copy or a file edited by hand is then
an error on load, never a silently different result. A file without a digest beside it (written
before digests existed, or copied without it) loads with a warning that names it;
`sha256sum -c FILE.sha256` checks one by hand.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
import warnings
from pathlib import Path

SUFFIX = ".sha256"
CHUNK = 1 << 20


class DigestError(ValueError):
    """A file whose content is not what was written."""


def digest_path(path: str | Path) -> Path:
    path = Path(path)
    return path.with_name(path.name + SUFFIX)


def sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(CHUNK):
            h.update(block)
    return h.hexdigest()


def write_digest(path: str | Path) -> Path:
    """Write the digest of the complete file `path` beside it (atomically);
    returns the digest file."""
    path = Path(path)
    out = digest_path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{out.name}.")
    with os.fdopen(fd, "w") as f:
        f.write(f"{sha256(path)}  {path.name}\n")
    os.replace(tmp, out)
    return out


def remove_digest(path: str | Path) -> None:
    digest_path(path).unlink(missing_ok=True)


def verify(path: str | Path, fix: str) -> bool:
    """Check `path` against its digest: True when it matches, False (with a warning) when it has
    none; a DigestError naming the file and `fix` (what to do) when the content differs or the
    digest file is unreadable."""
    path = Path(path)
    record = digest_path(path)
    if not record.is_file():
        warnings.warn(f"{path} has no digest ({record.name}): loaded unverified", stacklevel=2)
        return False
    try:
        expected = record.read_text().split()[0]
    except (OSError, UnicodeDecodeError, IndexError):
        raise DigestError(
            f"{record} is unreadable: the content of {path} cannot be verified; {fix}"
        ) from None
    if sha256(path) != expected:
        raise DigestError(
            f"{path} is not the file that was written (its sha256 differs from {record.name}): the "
            f"file is corrupt or was changed; {fix}"
        )
    return True
