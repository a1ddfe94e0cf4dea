"""Files in and out: JSON results, the course's trajectory CSV, tables, atomic run folders.

Nothing else in the package touches the file system (plots are saved by plotting.py).
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import math
import os
import shutil
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from p2a_jax.errors import InputError

#: Sample spacing of the course's trajectory CSV (MP.csv): s.
COURSE_CSV_DT = 0.05


# ----------------------------------------------------------------------------- JSON


def _plain(obj):
    """Arrays, numpy scalars and dataclasses -> JSON-ready Python values (NaN/inf -> None)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "__array__") and not isinstance(obj, (str, bytes)):
        arr = np.asarray(obj)
        return _plain(arr.tolist()) if arr.ndim else _plain(arr.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def write_json(path: str | Path, obj) -> None:
    """Write `obj` (dicts, lists, arrays, dataclasses) as indented JSON."""
    Path(path).write_text(json.dumps(_plain(obj), indent=2) + "\n")


def read_json(path: str | Path):
    """Read a JSON file. Raises InputError naming the file on a missing file or bad JSON."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: no such file; check the path") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read ({e})") from None
    except json.JSONDecodeError as e:
        raise InputError(f"{path}:{e.lineno}: not valid JSON ({e.msg})") from None


# ----------------------------------------------------------------------------- run folders


@contextlib.contextmanager
def output_dir(path: str | Path) -> Iterator[Path]:
    """Write a run folder atomically: yields a fresh temporary folder beside `path`, which is
    renamed to `path` only when the block finishes without an exception (an existing `path` is
    replaced). On an exception the temporary folder is removed and `path` is left as it was."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    if path.exists():
        old = path.parent / f".{path.name}.old-{os.getpid()}"
        os.replace(path, old)
    os.replace(tmp, path)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


# ----------------------------------------------------------------------------- course CSV


@dataclasses.dataclass(frozen=True)
class CourseReference:
    """A reference trajectory sampled at a fixed spacing (the course's 9-row CSV).

    Attributes:
      dt: s, sample spacing.
      pos: (T, 3) m, world frame (z up).
      vel: (T, 3) m/s.
      acc: (T, 3) m/s^2.
    """

    dt: float
    pos: np.ndarray
    vel: np.ndarray
    acc: np.ndarray

    @property
    def times(self) -> np.ndarray:
        """(T,) s from 0."""
        return self.dt * np.arange(self.pos.shape[0])

    @property
    def duration(self) -> float:
        return self.dt * (self.pos.shape[0] - 1)


def read_course_csv(path: str | Path, dt: float = COURSE_CSV_DT) -> CourseReference:
    """Read the course's trajectory CSV: 9 rows (px, py, pz, vx, vy, vz, ax, ay, az), one column per
    sample at spacing `dt`.

    Raises:
      InputError: naming `file:line` for a missing file, a wrong row count, unequal rows,
        non-numeric or non-finite values.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise InputError(f"{path}: no such file; check the path") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read as text ({e})") from None
    rows, linenos = [], []
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            values = [float(v) for v in line.split(",")]
        except ValueError:
            raise InputError(
                f"{path}:{lineno}: non-numeric value; the CSV holds comma-separated numbers only"
            ) from None
        if not all(math.isfinite(v) for v in values):
            raise InputError(f"{path}:{lineno}: NaN or infinite value")
        rows.append(values)
        linenos.append(lineno)
    if len(rows) != 9:
        raise InputError(
            f"{path}: {len(rows)} rows; the course CSV has 9 (px py pz vx vy vz ax ay az)"
        )
    for lineno, values in zip(linenos, rows, strict=True):
        if len(values) != len(rows[0]):
            raise InputError(
                f"{path}:{lineno}: {len(values)} values, but line {linenos[0]} has {len(rows[0])};"
                " every row needs one value per sample"
            )
    if len(rows[0]) < 2:
        raise InputError(f"{path}: {len(rows[0])} sample; the CSV needs at least 2 columns")
    data = np.asarray(rows, np.float64)
    return CourseReference(dt=dt, pos=data[0:3].T, vel=data[3:6].T, acc=data[6:9].T)


def write_course_csv(path: str | Path, pos, vel, acc) -> None:
    """Write (T, 3) position, velocity and acceleration in the course's 9-row CSV layout, one column
    per sample (the caller samples at COURSE_CSV_DT). Values are written with the shortest repr
    that reads back to the same float64, so `read_course_csv` returns them exactly.

    Raises:
      InputError: if the arrays are not (T, 3) with one common T >= 2, or hold NaN or inf.
    """
    arrays = [np.asarray(a, np.float64) for a in (pos, vel, acc)]
    shapes = [a.shape for a in arrays]
    if any(len(s) != 2 or s[1] != 3 for s in shapes) or len(set(shapes)) != 1 or shapes[0][0] < 2:
        raise InputError(f"pos, vel, acc of shapes {shapes}; give three (T, 3) arrays, T >= 2")
    data = np.concatenate([a.T for a in arrays], axis=0)
    if not np.all(np.isfinite(data)):
        raise InputError("the trajectory holds NaN or infinite values; nothing written")
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        for row in data:
            writer.writerow([repr(float(v)) for v in row])


def write_table(path: str | Path, header: Sequence[str], columns) -> None:
    """Write equal-length columns as a CSV with a header row.

    Args:
      header: (C,) column names.
      columns: (T, C) array-like.
    """
    data = np.asarray(columns, np.float64)
    if data.ndim != 2 or data.shape[1] != len(header):
        raise ValueError(f"table of shape {data.shape} does not match {len(header)} columns")
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        for row in data:
            writer.writerow([f"{v:.7g}" for v in row])
