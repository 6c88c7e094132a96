"""docs/extending.md, "A new recording format": the walk-through's reader, as written there, registered with
one call, is read by `inspect` and the auto recipe and converted into a LeRobot dataset."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from any2policy.data.messages import VectorMsg
from any2policy.data.readers import register_reader
from any2policy.data.readers.base import Recording, StreamInfo


class CsvRecording(Recording):
    """A rig's log as CSV: `t` (seconds), then state columns `s_*` and command columns `cmd_*`."""

    def __init__(self, path):
        super().__init__(path)
        self.table = pd.read_csv(self.path)

    def _topics(self) -> dict[str, list[str]]:
        cols = list(self.table.columns)
        return {"/state": [c for c in cols if c.startswith("s_")], "/cmd": [c for c in cols if c.startswith("cmd_")]}

    def streams(self) -> list[StreamInfo]:
        t = (self.table["t"].to_numpy() * 1e9).astype(np.int64)
        return [StreamInfo(topic, f"csv/{topic[1:]}", "csv", len(t), int(t[0]), int(t[-1]))
                for topic in self._topics()]

    def messages(self, streams=None):
        topics = self._topics()
        for row in self.table.itertuples(index=False):
            t_ns = round(row.t * 1e9)
            for topic, cols in topics.items():
                if streams is None or topic in streams:
                    values = np.array([getattr(row, c) for c in cols], np.float64)
                    yield topic, t_ns, VectorMsg(values, names=[c.split("_", 1)[1] for c in cols], kind="numeric")


@pytest.fixture
def csv_reader():
    from any2policy.data.readers import registry

    register_reader("csv", detect=lambda p: p.suffix == ".csv", open=CsvRecording)
    yield
    registry.READERS.pop("csv")


def test_a_registered_reader_is_inspected_and_converted(csv_reader, tmp_path):
    from any2policy.data.convert import ConvertOptions, convert
    from any2policy.data.inspect import inspect_text

    t = np.arange(0, 2.0, 0.01)  # 100 Hz
    log = pd.DataFrame({"t": t, "s_x": np.cos(t), "s_y": np.sin(t), "cmd_vx": -np.sin(t), "cmd_vy": np.cos(t)})
    path = tmp_path / "run.csv"
    log.to_csv(path, index=False)
    text = inspect_text(path)
    assert "/state" in text and "csv/cmd" in text and "200" in text
    s = convert(ConvertOptions(inputs=[path], out=tmp_path / "ds", write_mcap=False, write_assets=False))
    assert s.exit_code == 0 and s.episodes == 1, s.text()
    info = json.loads((tmp_path / "ds/meta/info.json").read_text())
    assert info["features"]["observation.state"]["names"] == ["x", "y"]
    assert info["features"]["action"]["names"] == ["vx", "vy"]
    df = pd.read_parquet(next((tmp_path / "ds/data").rglob("*.parquet")))
    state, ts = np.stack(df["observation.state"].to_numpy()), df["timestamp"].to_numpy()
    np.testing.assert_allclose(state[:, 0], np.cos(ts), atol=1e-3)  # the log's values at the grid's times
    with pytest.raises(ValueError, match="built in"):
        register_reader("mcap", detect=lambda p: False, open=CsvRecording)
