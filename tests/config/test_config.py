"""Loading, inheritance, overrides and validation of experiment YAML."""

import textwrap
from pathlib import Path

import pytest

import toy_components  # noqa: F401  (registers the toy components)
from nerfslam.config import ConfigError, load_experiment
from nerfslam.config.load import apply_overrides, parse_override, read_tree
from nerfslam.config.registry import names


def write(path, text):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(textwrap.dedent(text))
    return path


TOY = textwrap.dedent("""
    dataset: {name: toy, frames: 6}
    tracker: {name: toy}
    covariance: {name: toy}
    mapper: {name: toy}
""")


def test_inherit_relative_list_later_wins_dicts_merge_lists_replace(tmp_path):
    write(tmp_path / "conf" / "a.yaml", "x: {p: 1, q: 2}\nl: [1, 2, 3]\ns: a\n")
    write(tmp_path / "conf" / "b.yaml", "x: {q: 20}\ns: b\n")
    child = write(tmp_path / "exp" / "child.yaml", "inherit_from: [../conf/a.yaml, ../conf/b.yaml]\nl: [9]\n")
    data, origins = read_tree(child)
    assert data == {"x": {"p": 1, "q": 20}, "l": [9], "s": "b"}
    assert origins["x.p"].endswith("a.yaml") and origins["x.q"].endswith("b.yaml")
    assert origins["l"].endswith("child.yaml")


def test_inherit_single_path_and_cycle(tmp_path):
    write(tmp_path / "a.yaml", "inherit_from: b.yaml\nv: 1\n")
    write(tmp_path / "b.yaml", "inherit_from: a.yaml\n")
    with pytest.raises(ConfigError, match="cycle"):
        read_tree(tmp_path / "a.yaml")
    with pytest.raises(ConfigError, match="not found.*named by inherit_from"):
        write(tmp_path / "c.yaml", "inherit_from: missing.yaml\n")
        read_tree(tmp_path / "c.yaml")


def test_component_switch_in_a_child_file_drops_leftover_keys(tmp_path):
    write(tmp_path / "base.yaml", "mapper: {name: toy, rate: 0.5}\n")
    child = write(tmp_path / "child.yaml", "inherit_from: base.yaml\nmapper: {name: other}\n")
    assert read_tree(child)[0]["mapper"] == {"name": "other"}


def test_parse_override_reads_yaml_values():
    assert parse_override("mapper.iters=200") == ("mapper.iters", 200)
    assert parse_override("eval.protocols=[held_out]") == ("eval.protocols", ["held_out"])
    assert parse_override("dataset.path=/a/b=c") == ("dataset.path", "/a/b=c")
    with pytest.raises(ConfigError, match="dotted.key=value"):
        parse_override("mapper.iters")


def test_switching_component_on_command_line_starts_from_its_defaults(tmp_path):
    data = {"dataset": {"name": "synthetic", "scene": "office", "frames": 50}}
    origins = {"dataset.name": "f", "dataset.scene": "f", "dataset.frames": "f"}
    apply_overrides(data, origins, dict([parse_override("dataset.path=/d"), parse_override("dataset.name=replica")]),
                    "command line")
    assert data["dataset"] == {"name": "replica", "path": "/d"}
    assert origins == {"dataset.name": "command line", "dataset.path": "command line"}


def test_group_shorthand_loads_the_group_file(tmp_path):
    write(tmp_path / "dataset" / "replica.yaml", "name: replica\npath: /data/replica/room0\n")
    data, origins = {"dataset": {"name": "synthetic", "scene": "x"}}, {}
    apply_overrides(data, origins, {"dataset": "replica"}, "command line", [tmp_path])
    assert data["dataset"] == {"name": "replica", "path": "/data/replica/room0"}
    with pytest.raises(ConfigError, match="dataset/nope.yaml"):
        apply_overrides(data, origins, {"dataset": "nope"}, "command line", [tmp_path])


def test_interpolation_and_types(tmp_path):
    exp = write(tmp_path / "e.yaml", TOY + "seed: 3\ntrainer: {max_steps: '${seed}', max_time_s: 2}\n")
    cfg = load_experiment(exp).runs[0].config
    assert cfg.trainer.max_steps == 3 and cfg.trainer.max_time_s == 2.0 and isinstance(cfg.trainer.max_time_s, float)
    assert cfg.dataset.frames == 6 and type(cfg.mapper).__name__ == "ToyMapperConfig"


def test_exponents_without_a_dot_are_floats_in_files_and_overrides(tmp_path):
    # PyYAML alone reads 1e-3 as the string '1e-3' (YAML 1.1 wants a dot), which a float key rejects.
    exp = write(tmp_path / "e.yaml", TOY + "trainer: {max_time_s: 2e1}\n")
    cfg = load_experiment(exp, ["mapper.rate=5E-2"]).runs[0].config
    assert cfg.trainer.max_time_s == 20.0 and cfg.mapper.rate == 0.05
    assert parse_override("mapper.rate=-1.5e+2") == ("mapper.rate", -150.0)
    assert parse_override("dataset.path=1e-3x") == ("dataset.path", "1e-3x")  # not a number: still a string
    assert parse_override("log.tag=e5") == ("log.tag", "e5")


def test_unknown_key_names_key_file_and_closest(tmp_path):
    exp = write(tmp_path / "e.yaml", TOY + "trainer: {max_step: 3}\n")
    with pytest.raises(ConfigError) as err:
        load_experiment(exp)
    message = str(err.value)
    assert "trainer.max_step" in message and str(exp) in message and "did you mean max_steps?" in message


def test_unknown_key_from_command_line(tmp_path):
    exp = write(tmp_path / "e.yaml", TOY)
    with pytest.raises(ConfigError, match=r"mapper\.rat: unknown key \(from command line\); did you mean rate\?"):
        load_experiment(exp, ["mapper.rat=0.1"])


def test_a_mapping_given_on_the_command_line_for_a_number_is_blamed_on_the_command_line(tmp_path):
    exp = write(tmp_path / "e.yaml", TOY + "trainer: {max_time_s: 5}\n")  # another trainer key from the file
    with pytest.raises(ConfigError, match=r"trainer\.max_steps: expected int, got \{'x': 1\} \(dict\) \(from command line\)"):
        load_experiment(exp, ["trainer.max_steps={x: 1}"])


def test_wrong_type_names_key_and_expected_type(tmp_path):
    exp = write(tmp_path / "e.yaml", TOY)
    with pytest.raises(ConfigError, match=r"trainer\.max_steps: expected int, got 'many'"):
        load_experiment(exp, ["trainer.max_steps=many"])
    with pytest.raises(ConfigError, match=r"device: 'gpu' is not one of 'auto', 'cpu', 'cuda'"):
        load_experiment(exp, ["device=gpu"])
    with pytest.raises(ConfigError, match=r"eval\.protocols\[0\]: expected str"):
        load_experiment(exp, ["eval.protocols=[1]"])


def test_unknown_component_lists_registered(tmp_path):
    exp = write(tmp_path / "e.yaml", TOY)
    with pytest.raises(ConfigError) as err:
        load_experiment(exp, ["mapper.name=toyy"])
    assert "unknown mapper 'toyy'" in str(err.value) and "did you mean toy?" in str(err.value)
    for name in names("mapper"):
        assert name in str(err.value)


def test_plugins_must_import(tmp_path):
    exp = write(tmp_path / "e.yaml", TOY + "plugins: [no_such_module_here]\n")
    with pytest.raises(ConfigError, match="plugins: cannot import 'no_such_module_here'"):
        load_experiment(exp)


COMPONENT_FILES = sorted((Path(__file__).parents[2] / "conf").glob("*/*.yaml"))


@pytest.mark.parametrize("path", COMPONENT_FILES, ids=lambda p: f"{p.parent.name}/{p.stem}")
def test_component_file_mirrors_its_dataclass_defaults(path):
    """Every conf/<group>/<name>.yaml names every field of its config dataclass, at its default: it is
    the documentation of the defaults, so it may neither omit a key nor say another value."""
    import dataclasses

    import yaml

    from nerfslam.config.registry import lookup
    from nerfslam.config.validate import build_dataclass

    load_experiment(Path(__file__).parents[2] / "conf" / "smoke.yaml")  # registers the built-in components
    written = yaml.safe_load(path.read_text())
    config_cls = lookup(path.parent.name, written["name"]).config_cls
    fields = {f.name for f in dataclasses.fields(config_cls)}
    assert set(written) == fields, f"missing {sorted(fields - set(written))}, unknown {sorted(set(written) - fields)}"
    data, origins = read_tree(path)
    built = build_dataclass(config_cls, data, f"{path.parent.name}.", origins)
    assert dataclasses.replace(built, name="") == dataclasses.replace(config_cls(), name="")
