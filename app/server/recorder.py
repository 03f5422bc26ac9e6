"""Recordings: snapshots decimated from the 1 kHz loop into a CSV file per recording.

The rig process publishes every tick into the shared ring; the runtime reads the ring
(``pull``, before every write) and offers every k-th tick here, and the housekeeping
thread formats and writes the rows. So a slow disk delays the file, never a tick. Ticks
the runtime read too late to find in the ring are counted as lost samples, and the
recording says how many. Units are in the column names (SI, radians), as the header says.

Blinding: a sample taken while a blinded trial is on is written with its world columns
(the world, its intensity and blend, gravity, buoyancy, drag, render_limited) empty and
``sealed`` 1;
during an operator-blind session every torque and angle column is emptied too
(``sealed`` 2). The values go to a side file (``N.sealed.csv``: row number, level, then
the values) that no route serves. A download, allowed once nothing is blinded, merges
them back in.

Setup: each recording keeps how it began (the subject, the world and intensity, speed,
support, the calibration in force, the version;
:class:`~app.server.persistence.RecordingSetup`), and every download carries it
(:func:`recording_metadata`): the CSV as ``# key: value`` lines (:func:`comment_lines`)
before the column names, the OpenSim files (:func:`motion_file`, :func:`torque_file`) as
``key=value`` lines of their header. A recording begun while a blinded trial is on has
its setup's world sealed the same way: the header says ``hidden (blinded trial)`` for
world and intensity whenever the samples' world columns would be withheld.
"""

import array
import csv
import dataclasses
import io
import logging
import math
import os
import threading
from collections import deque
from collections.abc import Callable, Iterator
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from app.server.persistence import (
    STORAGE_ERRORS,
    ConflictError,
    RecordingRecord,
    RecordingSetup,
    Store,
)
from app.server.persistence.models import RECORDING_LABEL_MAX_LEN
from app.server.persistence.validation import check_text
from app.server.redaction import OPERATOR_WITHHELD, SNAPSHOT_WITHHELD
from exo_core.errors import Collector, check_number
from exo_core.model.storage import storage_chunks

log = logging.getLogger("exoworlds")

TICK_RATE_HZ = 1000.0
# Samples kept in memory while the disk refuses them; older ones are then counted lost.
MAX_PENDING_S = 600.0
SAMPLE_RATE_RANGE_HZ = (200.0, 1000.0)  # >= 200 Hz resolves a stride's torque profile
DEFAULT_SAMPLE_RATE_HZ = 250.0

# (snapshot field, unit suffix); pairs are split into _hip/_knee or _x/_y columns.
_COLUMNS: tuple[tuple[str, str], ...] = (
    ("t_s", ""),
    ("walking", ""),
    ("environment", ""),
    ("intensity", ""),
    ("blend", ""),
    ("gait_phase", ""),
    ("theta", "rad"),
    ("omega", "rad_s"),
    ("ankle_target_m", ""),
    ("ankle_actual_m", ""),
    ("tau_int", "nm"),
    ("tau_ref", "nm"),
    ("tau_motor", "nm"),
    ("tau_muscle", "nm"),
    ("gravity", "nm"),
    ("buoyancy", "nm"),
    ("drag", "nm"),
    ("grf_n", ""),
    ("render_limited", ""),
    ("safety_state", ""),
)
_POSITIONS = ("ankle_target_m", "ankle_actual_m")
SEALED = "sealed"  # the last column: what was sealed in the row (a level below)
NOT_SEALED, WORLD_SEALED, OPERATOR_SEALED = 0, 1, 2
STOPPED_STATES = ("FAULT", "ESTOP")  # the rig's names of a stop's states
HIDDEN = "hidden (blinded trial)"  # a header's world and intensity while they are sealed


def _version() -> str:
    try:
        return metadata.version("exoworlds")
    except metadata.PackageNotFoundError:  # run from a source tree never installed
        return "unknown"


SOFTWARE_VERSION = _version()


def _expanded() -> list[tuple[str, str]]:
    """(column name, snapshot field) for each column a snapshot fills."""
    columns = []
    for name, unit in _COLUMNS:
        if name in _POSITIONS:
            base = name.removesuffix("_m")
            columns += [(f"{base}_x_m", name), (f"{base}_y_m", name)]
        elif unit:
            columns += [(f"{name}_hip_{unit}", name), (f"{name}_knee_{unit}", name)]
        else:
            columns.append((name, name))
    return columns


def header() -> list[str]:
    """Column names, each carrying its unit (``theta_hip_rad``, ``ankle_target_x_m``)."""
    return [column for column, _ in _expanded()] + [SEALED]


# Where, in a row, the columns that name the world or its torque parts are.
_SEALED_COLUMNS = {
    WORLD_SEALED: [i for i, (_, f) in enumerate(_expanded()) if f in SNAPSHOT_WITHHELD],
    OPERATOR_SEALED: [
        i
        for i, (_, f) in enumerate(_expanded())
        if f in SNAPSHOT_WITHHELD or f in OPERATOR_WITHHELD
    ],
}


class _CsvFile:
    """An append-only CSV file, private from its creation (0600), whose every append is
    whole or undone: a write the disk refuses half-way is cut off again, so a full disk
    leaves no broken row, and the caller keeps the rows to retry."""

    def __init__(self, path: Path):
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        self._size = 0

    def append(self, rows: list[list[Any]]) -> None:
        buffer = io.StringIO()
        csv.writer(buffer).writerows(rows)
        data = memoryview(buffer.getvalue().encode("utf-8"))
        written = 0
        try:
            while written < len(data):
                written += os.pwrite(self._fd, data[written:], self._size + written)
        except OSError:
            os.ftruncate(self._fd, self._size)
            raise
        self._size += written

    def close(self) -> None:
        os.close(self._fd)


def merged_rows(path, sealed_path) -> Iterator[list[str]]:
    """A recording's rows with the sealed values put back (for a download after the
    reveal); a recording without a side file is its own file. A running recording gives
    the rows written when this began: read to its end, a download could chase a
    recorder that writes faster than the client reads, and never end."""
    with path.open("rb") as main_file:
        rows = csv.reader(_lines_within(main_file, os.fstat(main_file.fileno()).st_size))
        if not sealed_path.exists():
            yield from rows
            return
        with sealed_path.open(newline="", encoding="utf-8") as sealed_file:
            sealed = {int(r[0]): (int(r[1]), r[2:]) for r in csv.reader(sealed_file) if r}
        for n, row in enumerate(rows):
            level, values = sealed.get(n - 1, (NOT_SEALED, []))  # row 0 is the header
            columns = _SEALED_COLUMNS.get(level, [])
            if len(values) == len(columns):
                for i, value in zip(columns, values, strict=True):
                    row[i] = value
            yield row


def _lines_within(file, end: int) -> Iterator[str]:
    """The complete lines of a binary ``file`` within its first ``end`` bytes."""
    read = 0
    for line in file:
        read += len(line)
        if read > end or not line.endswith(b"\n"):
            return
        yield line.decode("utf-8")


ANTHROPOMETRIC = "anthropometric"  # a header's calibration when none was in force


def recording_metadata(
    record: RecordingRecord, setup: RecordingSetup, *, hidden: bool
) -> dict[str, str]:
    """How the recording began, as every download's header says it (key: one-line text);
    ``hidden``: the setup's world and intensity are withheld (it began in a blinded trial
    that is still blinded).

    Values the recording predates (made before setups were kept) read ``unknown``; a
    recording for no subject reads ``none``, one with no calibration in force
    ``anthropometric`` (and ``calibrated_at`` ``none``).
    """
    known = setup.software_version is not None

    def value(item: Any, missing: str = "unknown") -> str:
        if item is None:
            return missing if known else "unknown"
        return repr(item) if isinstance(item, float) else str(item)

    world = HIDDEN if hidden else value(setup.world)
    intensity = HIDDEN if hidden else value(setup.intensity)
    calibrated_at = None if setup.calibrated_at is None else setup.calibrated_at.isoformat()
    return {
        "exoworlds_recording": str(record.id),
        "label": " ".join(record.label.splitlines()),  # one line, whatever was typed
        "subject": value(setup.subject_code, "none"),
        "subject_id": value(setup.subject_id, "none"),
        "world": world,
        "intensity": intensity,
        "speed_m_s": value(setup.walking_speed_m_s),
        "body_weight_support": value(setup.body_weight_support),
        "started_at": record.started_at.isoformat(),
        "sample_rate_hz": repr(float(record.sample_rate_hz)),
        "calibration": value(setup.calibration_id, ANTHROPOMETRIC),
        "calibrated_at": value(calibrated_at, "none"),
        "exoworlds_version": value(setup.software_version),
    }


def comment_lines(metadata: dict[str, str]) -> str:
    """The ``# key: value`` lines a CSV download starts with. Readers skip them as
    comments (``pandas.read_csv(path, comment="#")``; a line that starts with ``#``)."""
    return "".join(f"# {key}: {text}\r\n" for key, text in metadata.items())


# The OpenSim exports: (CSV column, OpenSim column). The angles are already in OpenSim's
# convention (README "Conventions"), so only the unit changes: degrees, as .mot files are.
MOTION_COLUMNS = (
    ("t_s", "time"),
    ("theta_hip_rad", "hip_flexion_r"),
    ("theta_knee_rad", "knee_angle_r"),
)
_COORDINATES = (("hip", "hip_flexion_r"), ("knee", "knee_angle_r"))
# Torques about the same coordinates, N m: the muscles' named as OpenSim's inverse
# dynamics names a coordinate's moment, the rendered parts with their part's name.
_TORQUE_PARTS = (
    ("tau_muscle", ""),
    ("tau_motor", "_motor"),
    ("tau_int", "_interaction"),
    ("tau_ref", "_reference"),
    ("gravity", "_gravity"),
    ("buoyancy", "_buoyancy"),
    ("drag", "_drag"),
)
TORQUE_COLUMNS = (
    ("t_s", "time"),
    *(
        (f"{field}_{joint}_nm", f"{coordinate}{part}_moment")
        for field, part in _TORQUE_PARTS
        for joint, coordinate in _COORDINATES
    ),
)


def _sample(text: str) -> float:
    """A CSV field as a number; an empty one (a value still sealed) or a non-finite one
    is missing, NaN, as OpenSim writes missing values."""
    if not text:
        return math.nan
    number = float(text)
    return number if math.isfinite(number) else math.nan


def _table(rows: Iterator[list[str]], columns: tuple[tuple[str, str], ...]) -> np.ndarray:
    """``columns``' numbers from a recording's rows (its column names first)."""
    names = next(rows, header())  # a file the disk refused even its header: no samples
    missing = [csv_name for csv_name, _ in columns if csv_name not in names]
    if missing:
        raise ConflictError(
            f"the recording's file has no column {', '.join(missing)}, which the OpenSim "
            "file needs; download its CSV"
        )
    indices = [names.index(csv_name) for csv_name, _ in columns]
    values = array.array("d")  # 8 bytes a number: a long recording stays small
    for row in rows:
        # A row cut short is the one a running recording is writing now: not yet a sample.
        if len(row) == len(names):
            values.extend(_sample(row[i]) for i in indices)
    return np.frombuffer(values, dtype=float).reshape(-1, len(indices))


def motion_file(rows: Iterator[list[str]], metadata: dict[str, str]) -> Iterator[str]:
    """The right leg's hip and knee angles as an OpenSim .mot file (degrees), in chunks
    (the samples are read, and checked, before the first)."""
    table = _table(rows, MOTION_COLUMNS)
    angles = np.column_stack([table[:, 0], np.degrees(table[:, 1:])])
    return storage_chunks(
        [name for _, name in MOTION_COLUMNS],
        angles,
        name=f"exoworlds recording {metadata['exoworlds_recording']}: joint angles",
        in_degrees=True,
        metadata=metadata,
    )


def torque_file(rows: Iterator[list[str]], metadata: dict[str, str]) -> Iterator[str]:
    """The right leg's torques (N m), the muscles' and the rendered parts, as an OpenSim
    .sto file, in chunks (the samples are read, and checked, before the first)."""
    return storage_chunks(
        [name for _, name in TORQUE_COLUMNS],
        _table(rows, TORQUE_COLUMNS),
        name=f"exoworlds recording {metadata['exoworlds_recording']}: joint torques",
        in_degrees=False,
        metadata=metadata,
    )


# Below this a number is noise of the integration (a torque of 1e-323 Nm): written as 0,
# since denormals trip up readers that flush them (and say nothing a 0 would not).
_SMALLEST = 1e-300


def _number(value: float) -> str:
    return "0.0" if abs(value) < _SMALLEST else repr(value)


def _row(snap: Any) -> list[Any]:
    row: list[Any] = []
    for name, _ in _COLUMNS:
        value = getattr(snap, name)
        if isinstance(value, tuple):
            row += [_number(v) for v in value]
        elif isinstance(value, float):
            row.append(_number(value))
        elif isinstance(value, bool):
            row.append(int(value))
        elif name == "safety_state":
            row.append(value.lower())  # as the API names states: "active", "fault"
        else:
            row.append("" if value is None else value)
    return row


def decimation(sample_rate_hz: Any) -> int:
    """Ticks per sample for a requested rate; ParameterError outside 200-1000 Hz."""
    rate = check_number("sample_rate_hz", sample_rate_hz, *SAMPLE_RATE_RANGE_HZ, "Hz")
    return max(1, round(TICK_RATE_HZ / rate))


class Recorder:
    """At most one recording at a time; see the module docstring for the threads.

    Storage failures: samples the disk refuses stay queued (up to ``MAX_PENDING_S`` of
    them, older ones are then counted lost) and are written once it takes them again;
    ``n_samples`` counts only rows in the file. A stop that cannot write what is queued
    counts it lost; one that cannot store the recording's end is retried by the next
    ``stop``.
    """

    def __init__(
        self,
        store: Store,
        pull: Callable[[], None] = lambda: None,
        head: Callable[[], int] = lambda: 0,
        blinded: Callable[[], int] = lambda: NOT_SEALED,
    ):
        self._store = store
        self._pull = pull
        self._head = head
        self._blinded = blinded
        self._first_tick = 0
        self.lost_samples = 0
        # Samples taken with the drives stopped (fault or e-stop): a recording made
        # entirely in a stop holds no walk, and its listing says so.
        self.stopped_samples = 0
        self._lock = threading.Lock()
        self._queue: deque[Any] | None = None
        self._every = 1
        self._max_pending = 0
        self._record: RecordingRecord | None = None
        self._file: _CsvFile | None = None
        self._sealed_file: _CsvFile | None = None
        self._rows = 0
        self._failing: str | None = None  # why the disk refuses the rows, while it does
        self._unfinished: tuple[RecordingRecord, int, int] | None = None

    @property
    def current(self) -> RecordingRecord | None:
        """The recording in progress, or None."""
        return self._record

    @property
    def every(self) -> int:
        """Ticks per sample of the recording in progress."""
        return self._every

    @property
    def write_error(self) -> str | None:
        """Why samples are waiting in memory instead of the file (None when they are not)."""
        return self._failing

    def offer(self, snapshot: Any, tick: int) -> None:
        """A sample tick's snapshot (the runtime offers every ``every``-th tick); ticks
        from before the recording started are not its own. What is blinded now (a level
        above) is noted as it is offered, so those values are sealed when written."""
        queue = self._queue
        if queue is not None and tick >= self._first_tick:
            if len(queue) >= self._max_pending:
                self.lost_samples += 1  # the disk has refused samples for too long
                return
            queue.append((snapshot, self._blinded()))
            if snapshot.safety_state in STOPPED_STATES:
                self.stopped_samples += 1

    def lose(self, ticks: int) -> None:
        """``ticks`` ticks were gone from the ring before they were read."""
        if self._queue is not None:
            self.lost_samples += -(-ticks // self._every)

    def start(
        self, label: str, sample_rate_hz: float, setup: RecordingSetup | None = None
    ) -> RecordingRecord:
        """Start a recording; ConflictError if one is running.

        ``setup`` says how it begins (the version is filled in here). Its world is sealed
        if a trial is blinded now, as the first samples will be, or if the caller read it
        while one was.
        """
        found = Collector()  # both fields of the form, not the first wrong one
        with found.check():
            check_text("label", label, RECORDING_LABEL_MAX_LEN, min_len=1)
        with found.check():
            every = decimation(sample_rate_hz)
        found.done()
        setup = setup or RecordingSetup()
        setup = dataclasses.replace(
            setup,
            world_sealed=setup.world_sealed or self._blinded() != NOT_SEALED,
            software_version=SOFTWARE_VERSION,
        )
        with self._lock:
            if self._record is not None or self._unfinished is not None:
                busy = self._record or self._unfinished[0]  # type: ignore[index]
                raise ConflictError(
                    f"recording {busy.id} is running; stop it before starting another"
                )
            record, _ = self._store.start_recording_with_setup(label, TICK_RATE_HZ / every, setup)
            self._file = _CsvFile(self._store.recording_path(record.id))
            try:
                self._file.append([header()])
            except OSError:
                self._file.close()
                self._file = None
                self._store.finish_recording(record.id, 0)
                raise
            self._rows = 0
            self.lost_samples = 0
            self.stopped_samples = 0
            self._failing = None
            self._first_tick = self._head()
            self._every = every
            self._record = record
            self._max_pending = round(MAX_PENDING_S * TICK_RATE_HZ / every)
            self._queue = deque()
            return record

    def flush(self) -> None:
        """Housekeeping thread: write the samples taken since the last flush."""
        self._pull()
        with self._lock:
            self._write_pending()

    def stop(self) -> RecordingRecord:
        """Write what is left, close the file and mark the recording finished."""
        self._pull()
        with self._lock:
            if self._unfinished is None:
                if self._record is None:
                    raise ConflictError("no recording is running; start one first")
                if not self._write_pending():
                    assert self._queue is not None
                    self.lost_samples += len(self._queue)  # the disk never took them
                self._close()
            record, rows, lost, stopped = self._unfinished  # type: ignore[misc]
            finished = self._store.finish_recording(record.id, rows, lost, stopped)
            self._unfinished = None
            return finished

    def _close(self) -> None:
        assert self._record is not None and self._file is not None
        self._file.close()
        if self._sealed_file is not None:
            self._sealed_file.close()
        self._unfinished = (self._record, self._rows, self.lost_samples, self.stopped_samples)
        self._file = self._sealed_file = None
        self._queue = None
        self._record = None

    def _write_pending(self) -> bool:
        """Write the queued samples; False if the disk refused them (they stay queued)."""
        queue = self._queue
        if queue is None or not queue:
            return True
        batch = list(queue)
        rows, sealed = [], []
        for snapshot, level in batch:
            row = _row(snapshot)
            if level != NOT_SEALED:
                columns = _SEALED_COLUMNS[level]
                sealed.append([self._rows + len(rows), level, *(row[i] for i in columns)])
                for i in columns:
                    row[i] = ""
            row.append(level)
            rows.append(row)
        try:
            if sealed:  # the hidden values first, so no row claims values not kept
                self._sealed().append(sealed)
            assert self._file is not None
            self._file.append(rows)
        except STORAGE_ERRORS as error:
            if self._failing is None:
                log.warning(
                    "recording %d: samples wait in memory, the disk refuses them: %s",
                    self._record.id if self._record else -1,
                    error,
                )
            self._failing = str(error)
            return False
        for _ in batch:
            queue.popleft()
        self._rows += len(rows)
        if self._failing is not None:
            log.warning(
                "recording %d: the disk takes samples again",
                self._record.id if self._record else -1,
            )
            self._failing = None
        return True

    def _sealed(self) -> _CsvFile:
        if self._sealed_file is None:
            assert self._record is not None
            self._sealed_file = _CsvFile(self._store.sealed_path(self._record.id))
        return self._sealed_file


def finish_orphans(store: Store) -> list[int]:
    """Finish recordings a crash left open, with the rows their files hold; return ids.

    A killed server never marked them stopped; the file, flushed every housekeeping
    period, holds what was recorded up to the crash.
    """
    finished = []
    for record in store.list_recordings():
        if record.stopped_at is None:
            path = store.recording_path(record.id)
            rows = 0
            if path.exists():
                with path.open(encoding="utf-8") as lines:
                    rows = max(0, sum(1 for _ in lines) - 1)
            store.finish_recording(record.id, rows)
            finished.append(record.id)
    return finished
