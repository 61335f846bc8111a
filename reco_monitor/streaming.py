"""A replay's large tables written while it runs, so that what it holds does not grow with the log.

``estimates.parquet`` and ``detections.parquet`` get their rows block by block as the replay packs them
(:class:`~reco_monitor.frame_results.FrameResultStore`'s ``on_block``): each block becomes table rows with the
same functions that build the whole tables (:mod:`reco_monitor.tables`), collected into row groups of
:attr:`ParquetStream.row_group_rows` and written by a ``pyarrow.parquet.ParquetWriter`` to a temporary file
beside the final one (``.estimates.parquet.XXXX.tmp``). The drift trackers' per-frame rows (``tracks.parquet``)
leave each tracker in blocks of 1024 frames (:meth:`~reco_monitor.tracking.DriftTracker.take_track_rows`) for a
plain float64 file per calibration segment (:class:`TrackSpool`); at the end of the run they are read back a
block at a time into ``tracks.parquet`` (camera by camera, in the order of the whole table, with the reference
column, which is only known once the reference window has passed).

Nothing is renamed into place before the run has finished: :meth:`OutputStreams.commit` closes each file and
renames it over its final name (a finished run's files are complete, an unfinished run's absent or the
previous run's); :meth:`OutputStreams.abort` removes the temporary files. An interrupted run's resumable state
is the partial results (``reco_monitor.outputs``) and the estimators' state (``reco_monitor.replay_state``),
saved every 500 frames; a resumed run streams the tables again from its first frame (the trackers see every
frame again, from the saved rows), without decoding, inferring or estimating the frames the state covers. The files read back equal (``pandas.testing.assert_frame_equal``) the tables built whole
(``tests/test_streaming_outputs.py``, and the bundled recordings replayed by both).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import pandas as pd

__all__ = ["ParquetStream", "TrackSpool", "OutputStreams"]


def _write_error(exc: OSError, path: Path):
    from reco_monitor.outputs import OutputWriteError

    if isinstance(exc, OutputWriteError):
        return exc
    return OutputWriteError(exc.errno, exc.strerror or str(exc), str(path))


class ParquetStream:
    """One parquet file written a DataFrame chunk at a time, to a temporary name until :meth:`commit`.

    The schema is the first chunk's (pandas' own conversion, as ``DataFrame.to_parquet`` makes it), with any
    column that chunk had no value in typed from its dtype; chunks are collected into row groups of about
    ``row_group_rows`` (few row groups: the file's footer, held until it is closed, grows with their number).
    A string column without a single value in the whole file is written as pandas writes an all-None column
    (Arrow's null type), so that the file reads back as the table built whole would.
    """

    def __init__(self, path: Path, row_group_rows: int = 65536):
        self.path = Path(path)
        self.row_group_rows = int(row_group_rows)
        self.rows = 0
        self._writer = None
        self._schema = None
        self._pending: list = []
        self._pending_rows = 0
        self._has_values: dict[str, bool] = {}  # string columns: whether any chunk had a value in them
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=self.path.parent)
        except OSError as exc:
            raise _write_error(exc, self.path) from exc
        os.close(fd)
        self.tmp = Path(tmp)

    def _schema_for(self, df: pd.DataFrame):
        import pyarrow as pa

        template = df.head(1).copy()
        if len(template) == 0:
            return None
        for name in df.columns:
            if df[name].dtype == object and df[name].isna().all():  # no value in this chunk: a string column
                template[name] = pd.array(["-"], dtype="str")
        return pa.Schema.from_pandas(template, preserve_index=False)

    def write(self, df: pd.DataFrame) -> None:
        """Append ``df``'s rows (its columns those of every chunk)."""
        import pyarrow as pa

        if not len(df):
            return
        if self._schema is None:
            self._schema = self._schema_for(df)
            self._has_values = {f.name: False for f in self._schema if pa.types.is_large_string(f.type)
                                or pa.types.is_string(f.type)}
        table = pa.Table.from_pandas(df, schema=self._schema, preserve_index=False)
        for name, seen in self._has_values.items():
            if not seen and table.column(name).null_count < len(table):
                self._has_values[name] = True
        self._pending.append(table)
        self._pending_rows += len(table)
        self.rows += len(table)
        if self._pending_rows >= self.row_group_rows:
            self._flush()

    def _flush(self) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        if not self._pending:
            return
        table = pa.concat_tables(self._pending)
        self._pending, self._pending_rows = [], 0
        try:
            if self._writer is None:
                self._writer = pq.ParquetWriter(self.tmp, self._schema)
            self._writer.write_table(table, row_group_size=len(table))
        except OSError as exc:
            raise _write_error(exc, self.path) from exc

    def commit(self, empty: Callable[[], pd.DataFrame]) -> None:
        """Close the file and rename it over :attr:`path`; with no row written, ``empty()`` is written there
        instead (the table built whole, as the replay did before streaming)."""
        try:
            if self.rows == 0:
                empty().to_parquet(self.tmp, index=False)
            else:
                self._flush()
                self._writer.close()
                self._writer = None
                unset = [name for name, seen in self._has_values.items() if not seen]
                if unset:
                    self._without_values(unset)
            os.replace(self.tmp, self.path)
        except OSError as exc:
            self.abort()
            raise _write_error(exc, self.path) from exc

    def _without_values(self, names: list[str]) -> None:
        """Rewrite the file with the string columns ``names``, which hold no value, in Arrow's null type (a row
        group at a time), as ``to_parquet`` writes an all-None column."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        source = pq.ParquetFile(self.tmp)
        first = source.read_row_group(0).to_pandas().head(1)
        for name in names:
            first[name] = np.array([None], dtype=object)
        schema = pa.Schema.from_pandas(first, preserve_index=False)
        rewritten = self.tmp.with_name(self.tmp.name + ".nulls.tmp")
        try:
            with pq.ParquetWriter(rewritten, schema) as writer:
                for i in range(source.num_row_groups):
                    group = source.read_row_group(i)
                    columns = [pa.nulls(len(group)) if f.name in names else group.column(f.name) for f in schema]
                    writer.write_table(pa.Table.from_arrays(columns, schema=schema))
            os.replace(rewritten, self.tmp)
        finally:
            rewritten.unlink(missing_ok=True)

    def abort(self) -> None:
        """Drop the file (the final name keeps what it held)."""
        self._pending = []
        if self._writer is not None:
            try:
                self._writer.close()
            except Exception:  # a full disk: the file is removed anyway
                pass
            self._writer = None
        self.tmp.unlink(missing_ok=True)


#: Columns of a tracker's spooled rows: t, then value, filtered and level (18 channels each).
_SPOOL_WIDTH = 1 + 3 * 18


class TrackSpool:
    """One calibration segment's tracker rows on disk: float64 rows ``t, value (18), filtered (18), level
    (18)`` appended to ``path`` as the tracker hands over full blocks, read back a block at a time."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.rows = 0
        self.path.write_bytes(b"")

    def take(self, tracker) -> None:
        """Append the rows ``tracker`` hands over, if any (cheap when there are none)."""
        rows = tracker.take_track_rows()
        if rows is None:
            return
        t, raw, clean, level = rows
        block = np.concatenate([t[:, None], raw, clean, level], axis=1)
        assert block.shape[1] == _SPOOL_WIDTH
        try:
            with open(self.path, "ab") as f:
                block.astype(np.float64).tofile(f)
        except OSError as exc:
            raise _write_error(exc, self.path) from exc
        self.rows += len(block)

    def blocks(self, rows_per_block: int = 1024) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
        """The spooled rows as ``(t, value, filtered, level)``, ``rows_per_block`` at a time, in order."""
        with open(self.path, "rb") as f:
            done = 0
            while done < self.rows:
                n = min(rows_per_block, self.rows - done)
                block = np.fromfile(f, dtype=np.float64, count=n * _SPOOL_WIDTH).reshape(n, _SPOOL_WIDTH)
                done += n
                yield block[:, 0], block[:, 1:19], block[:, 19:37], block[:, 37:55]


class OutputStreams:
    """The streamed tables of one replay into ``out_dir`` (see the module docstring).

    ``add_block`` is the row store's ``on_block``; the trackers' spools are ``reco_monitor.monitor``'s
    (``monitor_log(track_spool_dir=...)``, the run's rows folder), read back through the result's
    ``tracks_parts``. ``commit`` writes what is left and renames the three files into place, in the order the
    whole tables were written.
    """

    #: The streamed files and their rows per row group (estimates: about 70 columns; detections and tracks: 12
    #: and 9, many rows per frame).
    FILES = (("estimates.parquet", 16384), ("detections.parquet", 65536), ("tracks.parquet", 65536))

    def __init__(self, out_dir: Path, regions: int, classical: bool, has_ground_truth: bool):
        from reco_monitor.tables import detections_table, estimates_table

        self.out_dir = Path(out_dir)
        self._estimates_table = lambda blocks: estimates_table(blocks, regions, classical, has_ground_truth)
        self._detections_table = detections_table
        streams = []
        try:
            for name, group_rows in self.FILES:
                for stale in self.out_dir.glob(f".{name}.*.tmp"):  # a killed run's (the folder is locked: ours)
                    stale.unlink(missing_ok=True)
                streams.append(ParquetStream(self.out_dir / name, row_group_rows=group_rows))
        except BaseException:
            for stream in streams:
                stream.abort()
            raise
        self.estimates, self.detections, self.tracks = streams

    def add_block(self, block) -> None:
        self.estimates.write(self._estimates_table([block]))
        self.detections.write(self._detections_table([block]))

    def _write_tracks(self, result) -> None:
        for part in result.tracks_parts():
            self.tracks.write(part)

    def commit(self, result, tail) -> None:
        """Write the rows ``tail`` (the row store's :meth:`tail_block`, or None) and the tracks of ``result``
        (a MonitorResult), then rename estimates, detections and tracks into place."""
        if tail is not None:
            self.add_block(tail)
        self._write_tracks(result)
        run = result.run
        self.estimates.commit(lambda: run.estimates_frame(result.regions))
        self.detections.commit(run.detections_frame)
        self.tracks.commit(result.tracks_frame)

    def abort(self) -> None:
        for stream in (self.estimates, self.detections, self.tracks):
            stream.abort()
