"""Size limits on what an input file may ask for, checked before anything is allocated.

A small file must not be able to make the loader allocate far more memory than it holds (a
pickle asking numpy for a huge empty array, a deflated npz member that inflates a thousandfold,
an npy header declaring more elements than its data carries). Each limit is generous for real
recordings; a file beyond one is a `DatasetError` naming the file and the limit.
"""

from __future__ import annotations

from pathlib import Path

from hapticpose.data.errors import DatasetError

#: Bytes of one episode file read into memory (the published pickles are about 0.2 MB).
MAX_FILE_BYTES = 512 * 2**20
#: Rows of one episode (the published ones have fewer than 2,000; at about 9 Hz a million rows
#: is more than a day of recording).
MAX_ROWS = 1_000_000
#: Bytes of any one array a file asks for, after decoding.
MAX_ARRAY_BYTES = 256 * 2**20
#: Bytes of all members of one ``.npz`` once uncompressed (taken from the zip directory before
#: any member is inflated).
MAX_DECOMPRESSED_BYTES = 512 * 2**20
#: Bytes of a store's JSON manifest.
MAX_MANIFEST_BYTES = 64 * 2**20


def mib(n: int) -> str:
    """``n`` bytes as a short MiB figure for messages."""
    return f"{n / 2**20:.0f} MiB"


def read_limited(p: Path) -> bytes:
    """The bytes of an episode file, refusing one larger than `MAX_FILE_BYTES` before reading.

    Raises:
        DatasetError: missing, unreadable, not a regular file, or too large.
    """
    try:
        size = p.stat().st_size
        if not p.is_file():
            raise DatasetError("not a regular file", path=str(p))
        if size > MAX_FILE_BYTES:
            raise DatasetError(f"file is {mib(size)}, more than the limit of "
                               f"{mib(MAX_FILE_BYTES)} for one episode", path=str(p))
        with p.open("rb") as fh:
            # Ask for what the stat said (+1 to see growth): read(n) allocates n bytes first.
            data = fh.read(size + 1)
        if len(data) > size:
            raise DatasetError("file grew while it was read", path=str(p))
        return data
    except FileNotFoundError:
        raise DatasetError("file does not exist", path=str(p)) from None
    except OSError as exc:
        raise DatasetError(f"cannot read file ({exc.strerror})", path=str(p)) from None
