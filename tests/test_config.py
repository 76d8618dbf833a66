"""Config: defaults < file < options < --set, typing, and errors that name key, file and type."""

from __future__ import annotations

import pytest

from facesynth.config import Field, config_hash, dump_config, load_config, load_yaml, parse_override
from facesynth.errors import ConfigError

SCHEMA = {
    "io": {"out": Field(None, str, "output folder", required=True)},
    "render": {
        "interpolation": Field("cubic", str, "remap interpolation", choices=("cubic", "linear")),
        "size": Field(224, int, "output size"),
        "quality": Field(95, int, "JPEG quality", check=lambda v: None if 1 <= v <= 100 else "must be 1..100"),
        "alpha": Field(0.5, float, "power"),
        "yaws": Field([0, 40], list, "target yaws"),
        "flip": Field(True, bool, "flip"),
        "seed": Field(None, int, "seed", nullable=True),
    },
}


def write(tmp_path, text):
    p = tmp_path / "c.yaml"
    p.write_text(text)
    return p


def test_defaults_file_and_overrides(tmp_path):
    p = write(tmp_path, "io: {out: o}\nrender:\n  size: 160\n  alpha: 1\n")
    cfg = load_config(SCHEMA, p, ["render.yaws=[0, 22, 75]", "render.flip=false", "render.seed=7",
                                  "render.interpolation=linear"])
    r = cfg["render"]
    assert r["size"] == 160 and r["yaws"] == [0, 22, 75] and r["flip"] is False and r["seed"] == 7
    assert r["alpha"] == 1.0 and isinstance(r["alpha"], float)
    assert r["interpolation"] == "linear" and r["quality"] == 95


def test_override_typing():
    assert parse_override("a.b=3") == ("a", "b", 3)
    assert parse_override("a.b=3.5") == ("a", "b", 3.5)
    assert parse_override("a.b=true") == ("a", "b", True)
    assert parse_override("a.b=null") == ("a", "b", None)
    assert parse_override("a.b=[1, 2]") == ("a", "b", [1, 2])
    assert parse_override("a.b=x=y") == ("a", "b", "x=y")
    with pytest.raises(ConfigError, match="section.key"):
        parse_override("nodot=1")


def test_unknown_key_names_key_and_file(tmp_path):
    p = write(tmp_path, "io: {out: o}\nrender:\n  sise: 3\n")
    with pytest.raises(ConfigError) as e:
        load_config(SCHEMA, p)
    msg = str(e.value)
    assert "render.sise" in msg and str(p) in msg and "size" in msg


def test_unknown_section(tmp_path):
    with pytest.raises(ConfigError, match="unknown section 'rendr'"):
        load_config(SCHEMA, write(tmp_path, "rendr: {}\n"))


def test_wrong_type_names_key_source_and_expectation(tmp_path):
    p = write(tmp_path, "io: {out: o}\nrender:\n  size: big\n")
    with pytest.raises(ConfigError) as e:
        load_config(SCHEMA, p)
    msg = str(e.value)
    assert "render.size" in msg and str(p) in msg and "expected integer" in msg and "'big'" in msg
    with pytest.raises(ConfigError, match=r"render.flip \(from --set render.flip=3\): expected true/false"):
        load_config(SCHEMA, None, ["io.out=o", "render.flip=3"])
    with pytest.raises(ConfigError, match="not one of cubic, linear"):
        load_config(SCHEMA, None, ["io.out=o", "render.interpolation=nearest"])
    with pytest.raises(ConfigError, match="must be 1..100"):
        load_config(SCHEMA, None, ["io.out=o", "render.quality=0"])
    with pytest.raises(ConfigError, match="must not be null"):
        load_config(SCHEMA, None, ["io.out=o", "render.size=null"])


def test_missing_required():
    with pytest.raises(ConfigError, match="io.out is required: output folder"):
        load_config(SCHEMA)
    assert load_config(SCHEMA, extra={"io": {"out": "x"}})["io"]["out"] == "x"


def test_safe_loader_refuses_python_tags(tmp_path):
    p = write(tmp_path, "render: !!python/object/apply:os.system ['echo hi']\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_yaml(p)


def test_resolved_config_round_trip_and_hash(tmp_path):
    cfg = load_config(SCHEMA, None, ["io.out=o", "render.size=100"])
    p = dump_config(cfg, tmp_path / "config.resolved.yaml")
    again = load_config(SCHEMA, p)
    assert again == cfg
    assert config_hash(cfg["render"]) == config_hash(dict(reversed(list(cfg["render"].items()))))


def test_settings_class_is_the_schema_section():
    """A generated settings class has the schema's keys, defaults and checks, and refuses a key
    the schema does not know (it never drops one silently)."""
    from facesynth.config import settings_class

    S = settings_class("render", SCHEMA["render"])
    s = S()
    assert s.to_config() == {k: f.default for k, f in SCHEMA["render"].items()}
    assert S.from_config({"size": 160}).size == 160 and S.from_config(None) == s
    assert S.from_config({"alpha": 1}).alpha == 1.0 and isinstance(S.from_config({"alpha": 1}).alpha, float)
    assert S().yaws is not S().yaws  # list defaults are not shared between instances
    with pytest.raises(ConfigError, match=r"unknown key render.sise .*size"):
        S.from_config({"sise": 3})
    with pytest.raises(ConfigError, match="render.quality: must be 1..100"):
        S(quality=0)
    with pytest.raises(ConfigError, match="render.interpolation: 'nearest' is not one of cubic, linear"):
        S.from_config({"interpolation": "nearest"})
    cfg = load_config(SCHEMA, None, ["io.out=o", "render.size=100"])
    assert S.from_config(cfg["render"]).to_config() == cfg["render"]


@pytest.mark.parametrize("command", ["bake", "landmarks", "render", "train-features", "evaluate"])
def test_shipped_config_file_is_the_schema_defaults(command):
    """configs/<command>.yaml (the commented defaults users copy) names every key of the stage's
    schema with exactly its default: the schema stays the one source of each default."""
    from pathlib import Path

    from facesynth import cli
    from facesynth.config import defaults

    spec = next(c for c in cli.COMMANDS if c[0] == command)
    schema = cli._schema(*spec[1:3])
    path = Path(__file__).resolve().parents[1] / "configs" / f"{command}.yaml"
    required = {k: "x" for k, f in schema["io"].items() if f.required}
    cfg = load_config(schema, path, extra={"io": required})
    want = defaults(schema)
    want["io"].update(required)
    assert cfg == want
    file = load_yaml(path)
    for section in set(schema) - {"io", "run"}:  # run options and paths mostly come from the command line
        assert set(file[section]) == set(schema[section]), section


def test_generated_settings_pickle_to_worker_processes():
    import pickle

    from facesynth.render.settings import RenderSettings
    from facesynth.runner import RunSettings

    for s in (RunSettings(workers=2), RenderSettings(size=160, targets=[0, 40])):
        assert pickle.loads(pickle.dumps(s)) == s


def test_a_retired_key_is_refused_with_what_replaced_it(tmp_path):
    """A setting that was replaced (`config.retire`) is refused with its replacement named, from a
    config file, from --set and from a settings class: not as a typo with a list of keys."""
    from facesynth import render
    from facesynth.render.settings import SCHEMA as RENDER_SCHEMA

    f = tmp_path / "c.yaml"
    f.write_text("render:\n  true_side_within: 25\n")
    for path, sets in ((f, []), (None, ["render.true_side_within=25"])):
        with pytest.raises(ConfigError, match=r"render.true_side_within is no longer a setting: "
                                              r"render.true_side_from replaced it"):
            load_config(RENDER_SCHEMA, path, sets)
    with pytest.raises(ConfigError, match="no longer a setting: render.true_side_from"):
        render.RenderSettings.from_config({"true_side_within": 25})
    with pytest.raises(ConfigError, match=r"unknown key render.true_side_withn \(known keys"):
        load_config(RENDER_SCHEMA, None, ["render.true_side_withn=25"])
