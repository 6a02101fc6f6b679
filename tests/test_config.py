"""Configs: defaults <- files <- --set, typed coercion, unknown keys with suggestions, JSON output."""

from __future__ import annotations

import dataclasses
import json
from typing import Literal

import pytest

from selfsup_depth.config import (
    build_config,
    check_keys,
    coerce_value,
    config_fields,
    config_to_dict,
    load_config_file,
    parse_overrides,
    write_config_json,
)
from selfsup_depth.engine import TrainerConfig
from selfsup_depth.recipes.base import RecipeConfig


@dataclasses.dataclass
class Optim:
    lr: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.999)


@dataclasses.dataclass
class Demo:
    epochs: int = 20
    use_mask: bool = True
    name: str = "demo"
    grad_clip: float | None = None
    frame_ids: tuple[int, ...] = (0, -1, 1)
    mode: Literal["ding", "choi"] = "ding"
    weights: dict = dataclasses.field(default_factory=dict)
    optim: Optim = dataclasses.field(default_factory=Optim)


def test_sources_layer_in_order_with_nested_and_dotted_keys():
    preset = {"epochs": 30, "optim": {"lr": 2e-4}}
    from_file = {"use_mask": False, "optim.betas": [0.5, 0.9]}
    overrides = parse_overrides(["epochs=5", "optim.lr=1e-3", "frame_ids=[0, 1]", 'weights={"a": 1}'])
    config = build_config(Demo, preset, from_file, overrides)
    assert config == Demo(
        epochs=5, use_mask=False, frame_ids=(0, 1), weights={"a": 1}, optim=Optim(lr=1e-3, betas=(0.5, 0.9))
    )
    assert Demo() == build_config(Demo)  # defaults untouched


@pytest.mark.parametrize(
    ("text", "hint", "expected"),
    [
        ("true", bool, True),
        ("Off", bool, False),
        ("7", int, 7),
        ("1e-4", float, 1e-4),
        ("3", float, 3.0),
        ("none", float | None, None),
        ("0.5", float | None, 0.5),
        ("0,-1,1", tuple[int, ...], (0, -1, 1)),
        ("", tuple[int, ...], ()),
        ("(1, 2)", tuple[int, float], (1, 2.0)),
        ("a,b", list[str], ["a", "b"]),
        ("choi", Literal["ding", "choi"], "choi"),
        ("4", Literal[3, 4], 4),
        ("hello", str, "hello"),
    ],
)
def test_strings_are_coerced_by_field_type(text, hint, expected):
    value = coerce_value(text, hint, "key")
    assert value == expected and type(value) is type(expected)


@pytest.mark.parametrize(
    ("value", "hint", "message"),
    [
        ("2.5", int, "epochs: expected int, got '2.5'"),
        (True, int, "epochs: expected int, got True"),
        ("maybe", bool, "expected bool"),
        (1, bool, "expected bool"),
        ("x", float, "expected float"),
        ("lee", Literal["ding", "choi"], "expected one of"),
        ("1,2,3", tuple[int, int], "expected 2 items"),
        (3, str, "expected str"),
        ("1,x", tuple[int, ...], r"epochs\[1\]: expected int"),
        ("{not json", dict, "expected a JSON object"),
    ],
)
def test_values_of_the_wrong_type_name_the_key(value, hint, message):
    with pytest.raises(ValueError, match=message):
        coerce_value(value, hint, "epochs")


def test_file_values_keep_their_json_types_and_yaml_strings_are_parsed():
    config = build_config(Demo, {"epochs": 3, "grad_clip": "1e-3", "frame_ids": [0, 1]})
    assert config.epochs == 3 and config.grad_clip == 1e-3 and config.frame_ids == (0, 1)
    with pytest.raises(ValueError, match=r"cfg\.json: epochs: expected int"):
        build_config(Demo, {"epochs": 2.5}, names=["cfg.json"])


def test_unknown_keys_list_the_valid_ones_with_a_close_match():
    with pytest.raises(
        ValueError, match=r"--set: unknown config key 'epoch' \(did you mean 'epochs'\?\); valid keys: "
    ):
        build_config(Demo, {"epoch": 3}, names=["--set"])
    with pytest.raises(ValueError, match=r"'optim.lrr' \(did you mean 'optim.lr'\?\).*optim.betas"):
        build_config(Demo, {"optim": {"lrr": 1}})
    with pytest.raises(ValueError, match=r"unknown config key 'zzz'; valid"):
        check_keys(["zzz"], ["epochs"])


def test_config_fields_resolve_postponed_annotations():
    fields = config_fields(RecipeConfig)
    assert fields["frame_ids"] == tuple[int, ...] and fields["learning_rate"] is float
    assert config_fields(TrainerConfig, "trainer.")["trainer.grad_clip"] == float | None
    with pytest.raises(TypeError, match="expected a dataclass type"):
        config_fields(dict)


def test_overrides_need_key_and_value():
    assert parse_overrides(["a=", "b = 2"]) == {"a": "", "b": " 2"}
    for bad in ("novalue", "=3"):
        with pytest.raises(ValueError, match="expected key=value"):
            parse_overrides([bad])


def test_json_and_yaml_files(tmp_path):
    (tmp_path / "c.json").write_text(json.dumps({"epochs": 4, "optim": {"lr": 0.01}}))
    assert build_config(Demo, load_config_file(tmp_path / "c.json")).optim.lr == 0.01
    (tmp_path / "bad.json").write_text("{epochs: 4")
    with pytest.raises(ValueError, match=r"bad\.json' is not valid JSON"):
        load_config_file(tmp_path / "bad.json")
    (tmp_path / "list.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match="expected a mapping"):
        load_config_file(tmp_path / "list.json")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_config_file(tmp_path / "missing.yaml")
    yaml = pytest.importorskip("yaml")
    (tmp_path / "c.yaml").write_text("epochs: 6\nframe_ids: [0, 1]\noptim:\n  lr: 1e-3\n")
    config = build_config(Demo, load_config_file(tmp_path / "c.yaml"))
    assert (config.epochs, config.frame_ids, config.optim.lr) == (6, (0, 1), 1e-3)
    (tmp_path / "code.yaml").write_text("epochs: !!python/object/apply:os.system ['echo hi']\n")
    with pytest.raises(ValueError, match="is not valid YAML"):  # safe_load: tags that run code are refused
        load_config_file(tmp_path / "code.yaml")
    assert yaml.safe_load("a: 1") == {"a": 1}


def test_yaml_without_pyyaml_says_what_to_do(tmp_path, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_yaml(name, *args, **kwargs):
        if name == "yaml":
            raise ImportError("No module named 'yaml'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_yaml)
    (tmp_path / "c.yml").write_text("epochs: 6\n")
    with pytest.raises(ImportError, match=r"PyYAML is not installed.*write the config as JSON"):
        load_config_file(tmp_path / "c.yml")


def test_resolved_config_is_written_as_plain_json(tmp_path):
    path = write_config_json(
        {"recipe": "demo", "recipe_config": Demo(), "run_dir": tmp_path}, tmp_path / "r" / "config.json"
    )
    data = json.loads(path.read_text())
    assert data["recipe_config"]["frame_ids"] == [0, -1, 1] and data["recipe_config"]["optim"]["betas"] == [0.9, 0.999]
    assert data["run_dir"] == str(tmp_path)
    assert build_config(Demo, data["recipe_config"]) == Demo()  # the file reads back to the same config
    assert config_to_dict(Demo())["optim"] == {"lr": 1e-4, "betas": [0.9, 0.999]}
