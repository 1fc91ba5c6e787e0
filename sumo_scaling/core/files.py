"""Atomic, reproducible output files: a temporary file renamed onto the target."""

from __future__ import annotations

import gzip
import io
import os
import tempfile
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

import pandas as pd


def write_atomic(
    path: str | os.PathLike, write: Callable[[Path], None], suffix: str = ".tmp"
) -> Path:
    """Call ``write(tmp_path)`` and rename the temporary file onto ``path``; the temporary
    file's name is unique to the call and ends with ``suffix``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    try:
        write(Path(tmp))
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return write_atomic(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def write_table(path: str | os.PathLike, table: pd.DataFrame) -> Path:
    """Write a DataFrame as Parquet, atomically and reproducibly."""
    return write_atomic(path, lambda tmp: table.to_parquet(tmp, index=False, compression="zstd"))


def write_table_parts(path: str | os.PathLike, parts: Iterable[pd.DataFrame]) -> Path:
    """Write DataFrames of the same columns as one Parquet file, one row group each, holding one
    part in memory at a time; atomic and reproducible."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    def write(tmp: Path) -> None:
        writer = None
        try:
            for part in parts:
                table = pa.Table.from_pandas(part, preserve_index=False)
                if writer is None:
                    writer = pq.ParquetWriter(tmp, table.schema, compression="zstd")
                writer.write_table(table)
        finally:
            if writer is not None:
                writer.close()

    return write_atomic(path, write)


@contextmanager
def open_text_output(path: Path, compressed: bool) -> Iterator[io.TextIOBase]:
    """A UTF-8 text file, gzip-compressed without name or time in its header if ``compressed``
    (the same text gives the same bytes)."""
    if not compressed:
        with open(path, "w", encoding="utf-8", newline="\n") as fh:
            yield fh
        return
    with (
        open(path, "wb") as raw,
        gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0, compresslevel=6) as gz,
        io.TextIOWrapper(gz, encoding="utf-8", newline="\n") as fh,
    ):
        yield fh
