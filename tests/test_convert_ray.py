"""`--backend ray`: the shard task as a Ray remote function (ray.init() locally), same dataset as local.

Slow by nature (a Ray worker is a fresh interpreter that imports lerobot), so one tiny recording.
"""

from __future__ import annotations

import pytest
from _synth_convert import assert_same_dataset, dataset_contents, rig_recipe, write_rig_mcap

from any2policy.data.convert import ConvertOptions, convert
from any2policy.data.recipe import Recipe

pytestmark = pytest.mark.xdist_group("convert")


def test_ray_backend_writes_the_same_dataset_as_local(tmp_path):
    pytest.importorskip("ray")
    rec = write_rig_mcap(tmp_path / "a.mcap", seconds=0.5)
    outs = {}
    for backend in ("local", "ray"):
        outs[backend] = tmp_path / backend
        s = convert(ConvertOptions(inputs=[rec], out=outs[backend], recipe=Recipe.from_dict(rig_recipe()),
                                   backend=backend, workers=1, write_mcap=False, write_assets=False))
        assert s.exit_code == 0 and s.episodes == 1, s.text()
    assert_same_dataset(dataset_contents(outs["local"], "local/rig"), dataset_contents(outs["ray"], "local/rig"))
