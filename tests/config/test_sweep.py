"""Sweep expansion: variants x grid, run ids, labels, differences."""

import dataclasses
import json
import textwrap
from pathlib import Path

import pytest

import toy_components  # noqa: F401
from nerfslam.config import ConfigError, load_experiment
from nerfslam.config.sweep import slug

REPO = Path(__file__).resolve().parents[2]

EXP = """
    name: sweep_test
    dataset: {name: toy, frames: 6}
    tracker: {name: toy}
    covariance: {name: toy}
    mapper: {name: toy}
    sweep:
      variants:
        slow mapper: {mapper.rate: 0.05}
        fast mapper: {mapper.rate: 0.5}
      grid:
        dataset.frames: [6, 9]
        seed: [0, 1]
"""


def test_variants_times_grid(tmp_path):
    (tmp_path / "e.yaml").write_text(textwrap.dedent(EXP))
    exp = load_experiment(tmp_path / "e.yaml")
    assert exp.name == "sweep_test" and len(exp.runs) == 8
    ids = [r.run_id for r in exp.runs]
    assert ids[0] == "slow-mapper__frames-6__seed-0" and len(set(ids)) == 8
    assert [r.sweep_index for r in exp.runs] == list(range(8))
    fast = [r for r in exp.runs if r.label == "fast mapper"]
    assert {(r.config.mapper.rate, r.config.dataset.frames, r.config.seed) for r in fast} == {
        (0.5, f, s) for f in (6, 9) for s in (0, 1)}
    assert exp.runs[0].differences(exp.base) == {"mapper.rate": (0.2, 0.05)}
    assert len({r.config_hash for r in exp.runs}) == 8


def test_command_line_wins_over_variants(tmp_path):
    (tmp_path / "e.yaml").write_text(textwrap.dedent(EXP))
    exp = load_experiment(tmp_path / "e.yaml", ["mapper.rate=0.9"])
    assert {r.config.mapper.rate for r in exp.runs} == {0.9}


def test_bad_variant_key_names_the_variant(tmp_path):
    text = textwrap.dedent(EXP).replace("mapper.rate: 0.5", "mapper.raet: 0.5")
    (tmp_path / "e.yaml").write_text(text)
    with pytest.raises(ConfigError, match="mapper.raet: unknown key \\(from sweep variant 'fast mapper'"):
        load_experiment(tmp_path / "e.yaml")


def test_duplicate_ids_and_bad_shapes(tmp_path):
    (tmp_path / "e.yaml").write_text(textwrap.dedent(EXP).replace("fast mapper", "Slow  mapper"))
    with pytest.raises(ConfigError, match="same run id"):
        load_experiment(tmp_path / "e.yaml")
    (tmp_path / "f.yaml").write_text(textwrap.dedent(EXP).replace("grid:", "gird:"))
    with pytest.raises(ConfigError, match="sweep.gird: unknown key"):
        load_experiment(tmp_path / "f.yaml")


def test_slug_is_filesystem_safe():
    assert slug("Weighted depth (1/var)") == "weighted-depth-1-var"
    assert slug(0.5) == "0.5"
    assert "/" not in slug("../../etc")


ONLINE_DIORAMA_HASH_BEFORE_GLOBAL_BA = "80ce84bf28603df5"
"""config_hash of conf/online.yaml's offline diorama run as committed before tracker.global_ba existed
(results/online at c4653ac, regenerated since with the global BA on)."""


@pytest.mark.parametrize("key, old, value", [("seeded_neighbors", 0, 1), ("fill_smoothness", 0.0, 10.0),
                                             ("global_ba", False, True), ("init_estimator", "ransac", "lmeds")])
def test_a_key_added_later_is_hashed_only_away_from_its_old_behaviour(key, old, value):
    """tracker.seeded_neighbors, fill_smoothness, global_ba and init_estimator came after finished
    runs: at the value that computes what those runs did (0, 0.0, False, ransac) a config keeps the hash it had without the key,
    pinned here by a hash recorded by a real run; any other value is a new run.  The run is set back
    to every later key's old value, and the flow to the half-resolution it had then (the defaults
    have moved on since)."""
    from nerfslam.config.sweep import _HASHED_UNLESS, config_hash

    old_values = [f"{k}={json.dumps(v)}" for k, v in _HASHED_UNLESS.items()
                  if not k.startswith("dataset.")]  # (the synthetic dataset has no distortion key)
    experiment = load_experiment(REPO / "conf" / "online.yaml", [*old_values, "tracker.flow.finest_scale=-1"])
    base = next(r for r in experiment.runs if r.run_id == "offline__scene-diorama").config
    assert getattr(base.tracker, key) == old
    changed = dataclasses.replace(base, tracker=dataclasses.replace(base.tracker, **{key: value}))
    assert config_hash(changed) != config_hash(base)
    assert config_hash(base) == ONLINE_DIORAMA_HASH_BEFORE_GLOBAL_BA
