"""Logging in words a user understands: `any2policy: converting 3 recordings with 2 workers`."""

from __future__ import annotations

import contextlib
import logging
import os
import sys

_CONFIGURED = False


class _StderrHandler(logging.StreamHandler):
    """Writes to `sys.stderr` as it is when a record is emitted, not as it was at set-up: where stderr is
    swapped (a notebook, a test runner capturing each test), a handler that kept the first stream wrote
    to a closed file and printed "--- Logging error ---" with a traceback instead of the message."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, _value) -> None:  # StreamHandler.__init__ / setStream assign it: always sys.stderr
        pass


def setup_logging(verbosity: int = 0) -> None:
    """0 = info, 1+ = debug, -1 = warnings only. Third-party chatter is kept at warning level."""
    global _CONFIGURED
    level = logging.DEBUG if verbosity > 0 else logging.WARNING if verbosity < 0 else logging.INFO
    root = logging.getLogger("any2policy")
    if not _CONFIGURED:
        handler = _StderrHandler()
        handler.setFormatter(logging.Formatter("%(name)s: %(message)s"))
        root.addHandler(handler)
        root.propagate = False
        _CONFIGURED = True
    root.setLevel(level)
    for noisy in ("datasets", "huggingface_hub", "urllib3", "PIL", "matplotlib", "absl", "OpenGL"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")


def get_logger(name: str) -> logging.Logger:
    """Loggers live under the `any2policy` namespace; pass `__name__`."""
    return logging.getLogger(name if name.startswith("any2policy") else f"any2policy.{name}")


def progress(iterable=None, **kwargs):
    """A tqdm progress bar on stderr that stays quiet when stderr is not a terminal and CI is set."""
    from tqdm.auto import tqdm

    kwargs.setdefault("dynamic_ncols", True)
    kwargs.setdefault("disable", None if not os.environ.get("ANY2POLICY_NO_PROGRESS") else True)
    return tqdm(iterable, **kwargs)


@contextlib.contextmanager
def hf_progress_bars_off():
    """Hide HF ``datasets``' own progress bars inside the block ("Map:", "Generating train split").

    lerobot saves every episode through ``Dataset.map`` and loads shards through ``load_dataset``:
    without this, converting the demo's 180 recordings prints ~800 bars of one-episode work under our
    own progress bar. lerobot's own ``SuppressProgressBars`` turns the bars back *on* when it exits,
    whatever they were before, so inside the block ``enable_progress_bar`` is a no-op. The previous
    setting comes back on exit.
    """
    from datasets.utils import logging as hf_logging

    was_on = hf_logging.is_progress_bar_enabled()
    enable = hf_logging.enable_progress_bar
    hf_logging.disable_progress_bar()
    hf_logging.enable_progress_bar = lambda: None
    try:
        yield
    finally:
        hf_logging.enable_progress_bar = enable
        if was_on:
            enable()


def quiet_libav() -> None:
    """Turn FFmpeg's own terminal log down to errors, process-wide.

    libx264 prints pages of per-frame statistics at INFO when an encoder closes. PyAV's log callback
    alone does not hold: lerobot's video writer calls ``av.logging.restore_default_callback()`` after
    each video, which puts FFmpeg's printing callback back; that callback obeys libav's level, set here.
    Failures still reach the user, as PyAV exceptions turned into DataError.
    """
    import av.logging

    av.logging.set_libav_level(av.logging.ERROR)
