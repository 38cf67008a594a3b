"""Host-side run logging: metrics.csv, metrics.jsonl, TensorBoard, a tqdm progress bar, plots.

Called by the host loop between jitted chunks only; nothing here touches device code.

Files under ``run_dir``:

- ``metrics.jsonl``: one JSON object per ``log`` call, ``{"step": int, key: value, ...}``.
  Non-finite values are written as ``null`` and named in ``"_nonfinite": {key: "nan"|"inf"|"-inf"}``
  (strict JSON: no ``NaN`` tokens), so ``read_jsonl`` never sees a non-standard file.
- ``metrics.csv``: ``step`` then every key in order of first appearance. Rows are appended; when
  a new key appears, the whole file is rewritten (atomically) with the wider header, older rows
  left blank in the new columns. Non-finite values are written as ``nan`` / ``inf`` / ``-inf``.
- ``tb/``: TensorBoard scalars via tensorboardX (finite values only).

Reopening a run folder (resume) keeps the rows already there; pass ``resume_step`` to drop rows
logged after the checkpoint the run resumes from, so the history has no duplicated steps.
"""

from __future__ import annotations

import csv
import io
import json
import logging as _stdlib_logging
import math
import os
import time
from pathlib import Path
from typing import Any, Iterable, TextIO

import numpy as np

_log = _stdlib_logging.getLogger(__name__)

CSV_NAME = "metrics.csv"
JSONL_NAME = "metrics.jsonl"
NONFINITE_KEY = "_nonfinite"


def _scalars(metrics: dict[str, Any]) -> dict[str, float | int]:
    """Metric dict -> plain Python numbers; arrays of size > 1 become ``key/i`` entries."""
    out: dict[str, float | int] = {}
    for key, value in metrics.items():
        if key == "step" or key == NONFINITE_KEY:
            raise ValueError(f"metric name {key!r} is reserved")
        arr = np.asarray(value)
        # kind "V" covers ml_dtypes floats (bfloat16) that numpy does not call numbers.
        if arr.dtype.kind not in "biufV" or arr.size == 0:
            raise TypeError(f"metric {key!r} is not a real number (dtype {arr.dtype})")
        as_int = arr.dtype.kind in "biu"
        flat = [int(v) if as_int else float(v) for v in arr.reshape(-1)]
        if arr.size == 1:
            out[key] = flat[0]
        else:
            out.update((f"{key}/{i}", v) for i, v in enumerate(flat))
    return out


def _nonfinite_name(x: float) -> str:
    return "nan" if math.isnan(x) else ("inf" if x > 0 else "-inf")


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    """Reads a ``metrics.jsonl`` (one object a line; a truncated last line is skipped)."""
    rows = []
    with open(path) as f:
        lines = f.read().splitlines()
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            if i == len(lines) - 1:  # a crash mid-write: the line was never finished
                _log.warning("%s: skipping a truncated last line", path)
                continue
            raise
    return rows


class RunLogger:
    """Writes metrics of a run to CSV, JSONL and TensorBoard, and drives a progress bar.

    Args:
      run_dir: the run folder (created if missing).
      tensorboard: also write TensorBoard event files under ``run_dir/tb``.
      progress_total: total env steps; a tqdm bar is shown when given.
      resume_step: when reopening a run, drop rows with ``step > resume_step``.
      progress_file: stream of the bar (default stderr).
    """

    def __init__(self, run_dir: str | os.PathLike, tensorboard: bool = True,
                 progress_total: int | None = None, resume_step: int | None = None,
                 progress_file: TextIO | None = None):
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.csv_path = self.run_dir / CSV_NAME
        self.jsonl_path = self.run_dir / JSONL_NAME
        self.history: list[dict] = []
        if self.jsonl_path.exists():
            self.history = [r for r in read_jsonl(self.jsonl_path)
                            if resume_step is None or r["step"] <= resume_step]
        self._keys: list[str] = []
        for row in self.history:
            self._add_keys(row)
        self._rewrite_jsonl()
        self._rewrite_csv()
        self._tb = None
        if tensorboard:
            from tensorboardX import SummaryWriter  # imported lazily: heavy, optional use

            self._tb = SummaryWriter(logdir=str(self.run_dir / "tb"))
        self._bar = None
        if progress_total is not None:
            from tqdm.auto import tqdm

            self._bar = tqdm(total=int(progress_total), unit="step", unit_scale=True,
                             dynamic_ncols=True, file=progress_file, desc="env steps")
        self._t0 = time.perf_counter()

    # ----------------------------------------------------------------------------- files
    def _add_keys(self, row: dict) -> bool:
        new = [k for k in row if k not in ("step", NONFINITE_KEY) and k not in self._keys]
        self._keys += new
        return bool(new)

    def _csv_row(self, row: dict) -> list[str]:
        nonfinite = row.get(NONFINITE_KEY, {})
        cells = [str(row["step"])]
        for k in self._keys:
            v = row.get(k)
            cells.append(nonfinite[k] if k in nonfinite else ("" if v is None else repr(v)))
        return cells

    def _rewrite_csv(self) -> None:
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        writer.writerow(["step", *self._keys])
        writer.writerows(self._csv_row(r) for r in self.history)
        _atomic_write(self.csv_path, buf.getvalue())

    def _rewrite_jsonl(self) -> None:
        _atomic_write(self.jsonl_path, "".join(json.dumps(r) + "\n" for r in self.history))

    def log(self, step: int, metrics: dict[str, Any]) -> dict:
        """Records ``metrics`` at ``step``; returns the JSON row written.

        Values may be Python numbers or numpy/jax scalars (arrays become ``key/i``). A non-finite
        value is written as null (JSON) / ``nan`` (CSV) and logged as a warning.
        """
        values = _scalars(metrics)
        row: dict[str, Any] = {"step": int(step)}
        nonfinite = {}
        for k, v in values.items():
            if isinstance(v, float) and not math.isfinite(v):
                nonfinite[k] = _nonfinite_name(v)
                row[k] = None
            else:
                row[k] = v
        if nonfinite:
            row[NONFINITE_KEY] = nonfinite
            _log.warning("step %d: non-finite metrics %s", step, nonfinite)
        self.history.append(row)
        with open(self.jsonl_path, "a") as f:
            f.write(json.dumps(row, allow_nan=False) + "\n")
        if self._add_keys(row):
            self._rewrite_csv()
        else:
            with open(self.csv_path, "a", newline="") as f:
                csv.writer(f, lineterminator="\n").writerow(self._csv_row(row))
        if self._tb is not None:
            for k, v in values.items():
                if k not in nonfinite:
                    self._tb.add_scalar(k, v, global_step=int(step))
        return row

    # ----------------------------------------------------------------------------- progress
    def progress(self, env_steps: int, extra: dict[str, Any] | None = None) -> None:
        """Moves the bar to ``env_steps``; ``extra`` (e.g. return) is shown after the rate/ETA."""
        if self._bar is None:
            return
        self._bar.update(max(0, int(env_steps) - self._bar.n))
        if extra:
            self._bar.set_postfix({k: _fmt(v) for k, v in extra.items()}, refresh=True)

    def close(self) -> None:
        """Flushes TensorBoard and closes the bar (idempotent)."""
        if self._tb is not None:
            self._tb.close()
            self._tb = None
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self) -> RunLogger:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _fmt(v: Any) -> str:
    try:
        return f"{float(np.asarray(v)):.4g}"
    except (TypeError, ValueError):
        return str(v)


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def plot_learning_curve(history: list[dict], x_key: str, y_keys: str | Iterable[str],
                        path_png: str | os.PathLike, title: str | None = None) -> Path:
    """Plots ``y_keys`` against ``x_key`` from a metrics history (rows lacking a value skipped).

    Uses matplotlib's Agg canvas directly, so it works headless and leaves the global backend
    alone. Returns the PNG path.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    y_keys = [y_keys] if isinstance(y_keys, str) else list(y_keys)
    fig = Figure(figsize=(6, 4), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for y in y_keys:
        pts = [(r[x_key], r[y]) for r in history
               if r.get(x_key) is not None and r.get(y) is not None]
        if pts:
            xs, ys = zip(*pts, strict=True)
            ax.plot(xs, ys, label=y)
        else:
            _log.warning("plot_learning_curve: no values for %r", y)
    ax.set_xlabel(x_key)
    ax.grid(alpha=0.3)
    if len(y_keys) == 1:
        ax.set_ylabel(y_keys[0])
    if ax.lines:
        ax.legend(loc="best")
    if title:
        ax.set_title(title)
    fig.tight_layout()
    path_png = Path(path_png)
    path_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path_png)
    return path_png
