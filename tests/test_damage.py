"""Damage named as damage (issue 26, item 1): a cut or byte-flipped MCAP / ROS 1 bag gives an error or a
salvage warning that says the file is damaged, where (byte offset, last good time) and why, from the
auto recipe, `inspect` and `convert` alike; never a recipe error such as "no per-frame stream"."""

from __future__ import annotations

import random
import re
from pathlib import Path

import pytest
from _synth_convert import write_rig_mcap
from _synth_recordings import write_ros1_bag

from any2policy.common.errors import ConfigError, DataError, TruncatedRecording
from any2policy.data.inspect import inspect_text
from any2policy.data.readers import open_recording
from any2policy.data.readers.integrity import check_bag, check_mcap, check_recording
from any2policy.data.recipe import Recipe

pytestmark = pytest.mark.xdist_group("convert")

DAMAGED = re.compile(r"damaged at byte (\d+) of (\d+): \S")


@pytest.fixture(scope="module")
def rigs(tmp_path_factory) -> dict[str, bytes]:
    """The bytes of two small rig recordings: all in one chunk (as a short real recording is), and in
    4 KiB chunks (a long one)."""
    d = tmp_path_factory.mktemp("rigs")
    return {"one_chunk": write_rig_mcap(d / "one.mcap", seconds=1.0).read_bytes(),
            "chunks": write_rig_mcap(d / "many.mcap", seconds=1.0, chunk_size=4096).read_bytes()}


@pytest.fixture(scope="module")
def bags(tmp_path_factory) -> dict[str, bytes]:
    d = tmp_path_factory.mktemp("bags")
    write_ros1_bag(d / "one.bag", None, n=300)
    write_ros1_bag(d / "many.bag", None, n=300, chunk_bytes=4096)
    write_ros1_bag(d / "bz2.bag", "bz2", n=300, chunk_bytes=4096)
    return {k: (d / f"{k}.bag").read_bytes() for k in ("one", "many", "bz2")}


def _flip(data: bytes, seed: int) -> tuple[bytes, int]:
    rng = random.Random(seed)
    k = rng.randrange(8, len(data))
    b = bytearray(data)
    b[k] ^= 1 << rng.randrange(8)
    return bytes(b), k


def _auto_recipe_outcome(path: Path, offset: int) -> str:
    """The auto recipe of a damaged file: a recipe whose warning names the damage, or the damage as the
    error. Anything else (a ConfigError from the recipe, another DataError) fails the test."""
    try:
        recipe = Recipe.from_auto(path)
    except TruncatedRecording as e:
        assert str(e).startswith(f"{path}: damaged at byte {offset} of "), str(e)
        assert "\n" not in str(e)
        return "error"
    except ConfigError as e:  # what the issue saw: "streams: no per-frame stream"
        pytest.fail(f"a recipe error instead of the damage: {e}")
    assert any(w.startswith(f"{path}: damaged at byte {offset} of ") for w in recipe.warnings), recipe.warnings
    return "recipe"


@pytest.mark.parametrize("kind", ["one_chunk", "chunks"])
@pytest.mark.parametrize("keep", [0.1, 0.5, 0.9])
def test_cut_mcap_is_damage_at_every_cut(tmp_path, rigs, kind, keep):
    data = rigs[kind]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * keep)])
    d = check_recording(cut)
    assert d is not None and d.offset is not None and d.offset <= cut.stat().st_size  # = size: cut between records
    assert DAMAGED.match(d.text()) and int(DAMAGED.match(d.text())[2]) == cut.stat().st_size
    assert "cut short" in d.reason
    outcome = _auto_recipe_outcome(cut, d.offset)
    if kind == "one_chunk" and keep == 0.1:  # nothing decodes before the cut
        assert outcome == "error"
    try:
        text = inspect_text(cut)
    except TruncatedRecording as e:
        assert str(e).startswith(f"{cut}: damaged at byte {d.offset}")
    else:
        assert f"damaged   at byte {d.offset} of " in text


@pytest.mark.parametrize("kind", ["one_chunk", "chunks"])
def test_byte_flipped_mcaps_are_damage_with_the_offset(tmp_path, rigs, kind):
    """10 seeded one-bit flips each: every one is found (chunk CRCs, data and summary CRCs, indexes
    against records) and reported with its offset by `inspect` and the auto recipe."""
    data = rigs[kind]
    outcomes = []
    for seed in range(10):
        flipped, k = _flip(data, seed)
        p = tmp_path / f"flip{seed}.mcap"
        p.write_bytes(flipped)
        d = check_mcap(p)
        assert d is not None, f"flip at byte {k} not found"
        # the damage is reported at or before the flipped byte (the record holding it), or, for a
        # changed byte that every record check passes, by a CRC without an offset
        assert d.offset is None or d.offset <= k, (k, d.text())
        text = inspect_text(p)
        assert "damaged   " in text and (d.offset is None or f"at byte {d.offset} of " in text), text
        outcomes.append(_auto_recipe_outcome(p, d.offset) if d.offset is not None else "crc")
    assert len(outcomes) == 10
    if kind == "one_chunk":  # most flips land in the one chunk: no observation is readable
        assert outcomes.count("error") >= 5, outcomes


def test_inspect_checks_the_data_behind_an_intact_summary(tmp_path, rigs):
    """A flipped chunk leaves the summary intact: the index alone shows nothing wrong, the check does."""
    data = bytearray(rigs["chunks"])
    k = len(data) // 3
    data[k] ^= 0x01
    p = tmp_path / "flip.mcap"
    p.write_bytes(bytes(data))
    assert "damaged" not in inspect_text(p, check=False)
    text = inspect_text(p)
    d = check_mcap(p)
    assert f"damaged   at byte {d.offset} of {len(data)}: " in text and "CRC" in d.reason or "decompress" in d.reason
    assert "the damaged chunk holds messages of" in text


def test_convert_with_the_auto_recipe_names_the_damage(tmp_path, rigs, capsys):
    from any2policy.cli import main

    # all in one chunk, a byte in it flipped: nothing readable -> one error line naming the damage, exit 2
    flipped = bytearray(rigs["one_chunk"])
    flipped[len(flipped) // 3] ^= 0x04
    p = tmp_path / "flip.mcap"
    p.write_bytes(bytes(flipped))
    d = check_mcap(p)
    rc = main(["convert", str(p), "--out", str(tmp_path / "o1"), "--no-mcap"])
    err = capsys.readouterr().err
    assert rc == 2 and f"{p}: damaged at byte {d.offset} of " in err and "Traceback" not in err
    assert "no per-frame stream" not in err and "empty episode" not in err

    # cut in 4 KiB chunks: the readable prefix is converted, the warning says where it ends and why
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(rigs["chunks"][: int(len(rigs["chunks"]) * 0.6)])
    d = check_mcap(cut)
    rc = main(["convert", str(cut), "--out", str(tmp_path / "o2"), "--no-mcap"])
    out = capsys.readouterr().out
    assert rc == 0 and f"warning: {cut}: damaged at byte {d.offset} of " in out
    assert "salvaged the readable prefix" in out

    # --on-error fail: the same damage stops the run, and it says "failed", not "skipped"
    rc = main(["convert", str(cut), "--out", str(tmp_path / "o3"), "--no-mcap", "--on-error", "fail"])
    cap = capsys.readouterr()
    assert rc == 2 and f"failed (--on-error fail): {cut}: damaged at byte {d.offset} of " in cap.out
    assert "skipped" not in cap.out + cap.err


@pytest.mark.parametrize("kind", ["one", "many", "bz2"])
@pytest.mark.parametrize("keep", [0.1, 0.5, 0.9])
def test_cut_bag_is_damage_with_the_offset(tmp_path, bags, kind, keep):
    data = bags[kind]
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: int(len(data) * keep)])
    d = check_bag(cut)
    assert d is not None and d.offset is not None and d.offset <= len(data) * keep
    rec = open_recording(cut)
    assert rec.damaged.startswith(f"damaged at byte {d.offset} of ") and "rosbags cannot open it" in rec.damaged
    n = 0
    with pytest.raises(TruncatedRecording) as e:
        for _ in rec.messages():
            n += 1
    assert str(e.value).startswith(f"{cut}: damaged at byte {d.offset} of ") and e.value.offset == d.offset
    if kind == "one":  # an uncompressed chunk cut short: its complete records are read all the same
        assert n > 0
    _auto_recipe_outcome(cut, d.offset)


def test_byte_flipped_bags_never_give_a_bare_or_recipe_error(tmp_path, bags):
    """10 seeded flips of a bag (which has no CRCs: a flipped pixel is undetectable): reading either
    succeeds, or stops with the damage named (offset, reason) or a decode error naming topic and time;
    the auto recipe never fails with a recipe error; no reason is empty."""
    counts = {"clean": 0, "damage": 0, "decode": 0}
    for seed in range(10):
        flipped, _ = _flip(bags["many"], 100 + seed)
        p = tmp_path / f"flip{seed}.bag"
        p.write_bytes(flipped)
        d = check_bag(p)
        try:
            rec = open_recording(p)
            for _ in rec.messages():
                pass
            counts["clean"] += 1
        except TruncatedRecording as e:
            counts["damage"] += 1
            assert DAMAGED.search(str(e)) and not re.search(r"Error: *[;)]|Error: *$", str(e)), str(e)
        except DataError as e:
            counts["decode"] += 1
            assert re.match(rf"{re.escape(str(p))}: /\S+ @ \d+\.\d{{9}} s: ", str(e)), str(e)
        if d is not None and d.offset is not None:
            _auto_recipe_outcome(p, d.offset)
        elif d is None:
            Recipe.from_auto(p)  # an undetectable flip (a pixel): a recipe as usual
    assert sum(counts.values()) == 10
    assert counts["damage"] >= 2, counts  # structural flips (lengths, times, the index) are found


def test_targeted_bag_damage_is_found(tmp_path, bags):
    """The places a bag's structure can be checked: the index section, a record header, the header's
    index position."""
    data = bags["many"]
    for where, k in (("index", len(data) - 30), ("record header", 13 + 4 + 10), ("index_pos", None)):
        b = bytearray(data)
        if k is None:  # point the header's index_pos past the end of the file
            pos = b.index(b"index_pos=") + len("index_pos=")
            b[pos + 3] ^= 0x40
        else:
            b[k] ^= 0xFF
        p = tmp_path / "t.bag"
        p.write_bytes(bytes(b))
        d = check_bag(p)
        assert d is not None and d.offset is not None, where
        assert inspect_text(p).count("damaged   at byte") == 1, where


def test_a_library_error_without_a_message_still_has_a_reason(tmp_path, bags, monkeypatch):
    """rosbags raises some errors without a message (`AssertionError()`): the reason is never empty."""
    p = tmp_path / "ok.bag"
    p.write_bytes(bags["many"])
    rec = open_recording(p)

    def broken(*a, **kw):
        yield from ()
        raise AssertionError()

    monkeypatch.setattr(rec._reader, "messages", broken)
    with pytest.raises(TruncatedRecording) as e:
        list(rec.messages())
    assert "AssertionError (no message)" in str(e.value) and not str(e.value).rstrip().endswith(":")
