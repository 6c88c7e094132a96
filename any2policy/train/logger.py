"""Training logs: `metrics.csv` (the record), TensorBoard (`tb/`), `curves.png`, and a tqdm bar.

The CSV is the source of truth: tests compare its loss column between an interrupted and an
uninterrupted run, and the curve PNG and model card are drawn from it. On resume, rows logged after
the restored checkpoint (the killed run got further than its last checkpoint) are dropped, so the file
reads as one uninterrupted run.
"""

from __future__ import annotations

import csv
import math
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from any2policy.common.io import atomic_path, atomic_write_text
from any2policy.common.log import progress

FIXED = ("step", "wall_s", "samples_per_s", "lr")


class RunLogger:
    """Rank-0 logger for one run directory. `log(step, metrics)` appends a CSV row + TensorBoard scalars."""

    def __init__(self, run_dir: str | Path, *, total_steps: int, start_step: int = 0, enabled: bool = True,
                 show_progress: bool = True):
        self.run_dir = Path(run_dir)
        self.csv_path = self.run_dir / "metrics.csv"
        self.enabled = enabled
        self._rows: list[dict[str, Any]] = []
        self._keys: list[str] = list(FIXED)
        self._tb = None
        self._t0 = time.perf_counter()
        self._last_t, self._last_samples = self._t0, 0
        self.bar = None
        if not enabled:
            return
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if self.csv_path.is_file():  # resume: keep rows up to the restored step
            with open(self.csv_path, newline="") as f:
                reader = csv.DictReader(f)
                self._keys = list(reader.fieldnames or FIXED)
                self._rows = [r for r in reader if int(r["step"]) <= start_step]
            self._rewrite()
        from torch.utils.tensorboard import SummaryWriter

        self._tb = SummaryWriter(str(self.run_dir / "tb"), purge_step=start_step + 1 if start_step else None)
        if show_progress:
            self.bar = progress(total=total_steps, initial=start_step, desc="train", unit="step")

    def _rewrite(self) -> None:
        with atomic_path(self.csv_path) as tmp, open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self._keys, extrasaction="ignore")
            w.writeheader()
            w.writerows(self._rows)

    def log(self, step: int, metrics: Mapping[str, float], *, samples_seen: int, lr: float) -> dict[str, Any]:
        """Record one row. samples/s is measured since the previous row (the bar shows it live)."""
        now = time.perf_counter()
        rate = (samples_seen - self._last_samples) / max(1e-9, now - self._last_t) if self._last_samples else math.nan
        self._last_t, self._last_samples = now, samples_seen
        row = {"step": step, "wall_s": round(now - self._t0, 3), "samples_per_s": round(rate, 2), "lr": lr,
               **{k: float(v) for k, v in metrics.items()}}
        if not self.enabled:
            return row
        new_keys = [k for k in row if k not in self._keys]
        self._rows.append(row)
        if new_keys:  # a metric appeared: widen the header (files are small, rewrite once)
            self._keys += new_keys
            self._rewrite()
        else:
            with open(self.csv_path, "a", newline="") as f:
                csv.DictWriter(f, fieldnames=self._keys, extrasaction="ignore").writerow(row)
        for k, v in row.items():
            if k != "step" and isinstance(v, float) and math.isfinite(v):
                self._tb.add_scalar(k, v, step)
        if self.bar is not None:
            shown = {k: f"{row[k]:.4g}" for k in ("loss",) if k in row}
            if math.isfinite(rate):
                shown["samples/s"] = f"{rate:.0f}"
            self.bar.set_postfix(shown, refresh=False)
        return row

    def advance(self, n: int = 1) -> None:
        if self.bar is not None:
            self.bar.update(n)

    def rows(self) -> list[dict[str, Any]]:
        return list(self._rows)

    def plot(self, path: str | Path | None = None) -> Path | None:
        """`curves.png`: every logged metric (except bookkeeping) against step, one panel each."""
        if not self.enabled or not self._rows:
            return None
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        keys = [k for k in self._keys if k not in ("step", "wall_s")]
        n = len(keys)
        cols = min(3, n)
        rows = math.ceil(n / cols)
        fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 2.8 * rows), squeeze=False)
        steps = [int(r["step"]) for r in self._rows]
        for ax, k in zip(axes.flat, keys):
            vals = [float(r[k]) if r.get(k) not in (None, "") else math.nan for r in self._rows]
            ax.plot(steps, vals, lw=1.2)
            ax.set_title(k, fontsize=9)
            ax.set_xlabel("step", fontsize=8)
            if k.startswith("loss") and all(v > 0 for v in vals if math.isfinite(v)) and any(map(math.isfinite, vals)):
                ax.set_yscale("log")
            ax.grid(alpha=0.3)
        for ax in list(axes.flat)[n:]:
            ax.axis("off")
        fig.tight_layout()
        path = Path(path or self.run_dir / "curves.png")
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=110, format="png")
        plt.close(fig)
        return path

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()
        if self.bar is not None:
            self.bar.close()


def render_card(template: str | Path, fields: Mapping[str, Any], out: str | Path) -> Path:
    """Fill `{name}` placeholders of a Markdown template (missing names render as `n/a`)."""

    class _Default(dict):
        def __missing__(self, key: str) -> str:
            return "n/a"

    text = Path(template).read_text().format_map(_Default({k: str(v) for k, v in fields.items()}))
    atomic_write_text(out, text)
    return Path(out)
