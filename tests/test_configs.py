"""Every YAML file under configs/ loads into its dataclass, and a misspelt key, a wrong type or an out-of-range
value in it is refused with a HybridVioError that names the file, the key and what is allowed.

Each file is edited in memory (one change at a time) and written to a temporary file; the refusal comes from
`hybrid_vio.config.load_config`, exactly as the CLI would load the file.
"""
import copy
import dataclasses
import importlib
import re
import types
import typing
from pathlib import Path

import pytest
import yaml

from conftest import REPO_ROOT
from hybrid_vio.config import load_config, load_yaml_mapping
from hybrid_vio.errors import HybridVioError

CONFIGS = REPO_ROOT / "configs"
CLASSES = {  # configs/<folder> -> the dataclass its files are loaded into
    "model": ("network.config", "ModelConfig"),
    "graph": ("graph.config", "EstimatorConfig"),
    "synthetic": ("hybrid_vio.synthetic.config", "SyntheticDatasetConfig"),
    "calibration": ("hybrid_vio.datasets.kitti", "KittiImuTiming"),
    "train": ("hybrid_vio.training", "TrainConfig"),
}
FILES = sorted(CONFIGS.rglob("*.yaml"))
IDS = [str(p.relative_to(CONFIGS)) for p in FILES]
RANGE_WORDS = re.compile(r"must be|allowed|within|\[|\(|>|<")
EXPECTED_TYPE = {float: "expected a number", int: "expected a whole number", bool: "expected true or false",
                 str: "expected a string"}


def config_class(path: Path):
    folder = path.relative_to(CONFIGS).parts[0]
    module, name = CLASSES[folder]
    return getattr(importlib.import_module(module), name)


def scalar_fields(cls, prefix=()):
    """(key path tuple, type) of the int / float / bool / str / Literal fields of cls and of its nested dataclass
    fields (one level down)."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        if typing.get_origin(hint) in (typing.Union, types.UnionType):
            args = [a for a in typing.get_args(hint) if a is not type(None)]
            hint = args[0] if len(args) == 1 else hint
        if dataclasses.is_dataclass(hint):
            if not prefix:
                out += scalar_fields(hint, (f.name,))
        elif hint in (int, float, bool, str) or typing.get_origin(hint) is typing.Literal:
            out.append((prefix + (f.name,), hint))
    return out


def with_value(data: dict, key: tuple, value) -> dict:
    data = copy.deepcopy(data)
    node = data
    for part in key[:-1]:
        node = node.setdefault(part, {})
    node[key[-1]] = value
    return data


def load_edited(tmp_path, data, cls):
    path = tmp_path / "edited.yaml"
    path.write_text(yaml.dump(data, Dumper=getattr(yaml, "CSafeDumper", yaml.SafeDumper), sort_keys=False))
    return load_config(path, cls), path


def misspell(key: str) -> str:
    """Two neighbouring letters swapped (or, for a short key, one doubled)."""
    i = next((i for i in range(1, len(key) - 1) if key[i] != key[i + 1] and key[i].isalpha()
              and key[i + 1].isalpha()), None)
    return key + key[-1] if i is None else key[:i] + key[i + 1] + key[i] + key[i + 2:]


def test_every_config_folder_has_a_class():
    folders = {p.relative_to(CONFIGS).parts[0] for p in FILES}
    assert folders <= set(CLASSES), folders - set(CLASSES)
    assert {"model", "graph", "synthetic", "calibration"} <= folders


@pytest.mark.parametrize("path", FILES, ids=IDS)
def test_config_loads(path):
    config = load_config(path, config_class(path))
    data = load_yaml_mapping(path)
    for key, value in data.items():  # every key of the file reaches the dataclass
        if isinstance(value, (int, float, str, bool)):
            assert getattr(config, key) == value, key


@pytest.mark.parametrize("path", FILES, ids=IDS)
def test_misspelt_top_level_key_is_refused(path, tmp_path):
    cls = config_class(path)
    data = load_yaml_mapping(path)
    allowed = sorted(f.name for f in dataclasses.fields(cls))
    for key in list(data):
        wrong = misspell(key)
        edited = {(wrong if k == key else k): v for k, v in data.items()}
        with pytest.raises(HybridVioError) as err:
            load_edited(tmp_path, edited, cls)
        e = err.value
        assert e.key == wrong and e.path == str(tmp_path / "edited.yaml")
        assert f"allowed keys: {', '.join(allowed)}" in e.what
        assert f"key '{wrong}'" in str(e)


@pytest.mark.parametrize("path", FILES, ids=IDS)
def test_a_key_given_twice_is_refused_naming_its_line(path, tmp_path):
    """YAML itself keeps the last of two equal keys: a config edited by appending a line would change silently."""
    lines = path.read_text().splitlines()
    first = next(line for line in lines if line and not line[0].isspace() and not line.startswith("#"))
    twice = tmp_path / "twice.yaml"
    twice.write_text("\n".join(lines + [first]) + "\n")
    key = first.split(":")[0]
    with pytest.raises(HybridVioError, match=rf"twice.yaml:{len(lines) + 1}: not valid YAML \(key '{key}' is given "
                                             "twice"):
        load_config(twice, config_class(path))


@pytest.mark.parametrize("text", [
    "base: &b {x: 1, y: 2}\nother:\n  <<: *b\n  x: 3\n",
    # an anchor inside a merge, used again: flattening rewrote its node before the alias reaches it
    "base: &base {x: 1, y: 1}\njob1: {<<: &common {<<: *base, x: 2}, z: 3}\njob2: *common\n",
    "s: !!set {a, b}\n",
])
def test_merges_may_still_override_and_the_strict_loader_reads_what_the_safe_one_does(text):
    from hybrid_vio.config import _StrictLoader
    assert yaml.load(text, Loader=_StrictLoader) == yaml.safe_load(text)


@pytest.mark.parametrize("text, says", [
    ("a: !!map foo\n", "tagged.yaml:1: not valid YAML (expected a mapping node"),
    ("a: !!set foo\n", "tagged.yaml:1: not valid YAML (expected a mapping node"),
    ("a: !!map [1, 2]\n", "tagged.yaml:1: not valid YAML (expected a mapping node"),
    ("? [1, 2]\n: 1\n", "tagged.yaml:1: not valid YAML (found unhashable key"),
    ("a: &a {k: 1}\nb: &b {j: 1}\nc: {<<: *a, <<: *b}\n", "tagged.yaml:3: not valid YAML (key '<<' is given twice"),
    ("a: 2020-13-45\n", "tagged.yaml: not valid YAML (month must be in 1..12"),
])
def test_yaml_that_is_not_valid_is_a_one_line_error(tmp_path, text, says):
    path = tmp_path / "tagged.yaml"
    path.write_text(text)
    with pytest.raises(HybridVioError) as err:
        load_yaml_mapping(path)
    assert says in str(err.value)


@pytest.mark.parametrize("path", FILES, ids=IDS)
def test_wrong_type_is_refused_naming_key_and_type(path, tmp_path):
    cls = config_class(path)
    data = load_yaml_mapping(path)
    fields = scalar_fields(cls)
    assert fields
    for key, hint in fields:
        literal = typing.get_origin(hint) is typing.Literal
        wrong = "not-a-value" if literal or hint is not str else 12345
        with pytest.raises(HybridVioError) as err:
            load_edited(tmp_path, with_value(data, key, wrong), cls)
        e = err.value
        assert e.key == ".".join(key), (key, str(e))
        if literal:
            assert "allowed values: " + ", ".join(map(repr, typing.get_args(hint))) in e.what
        else:
            assert EXPECTED_TYPE[hint] in e.what, (key, e.what)


@pytest.mark.parametrize("path", FILES, ids=IDS)
def test_nan_and_infinity_are_refused_in_every_float_field(path, tmp_path):
    cls = config_class(path)
    data = load_yaml_mapping(path)
    floats = [key for key, hint in scalar_fields(cls) if hint is float]
    for i, key in enumerate(floats):
        # every field NaN; infinity takes the same branch of the loader, so one field shows it
        for value in (float("nan"), float("inf"), -float("inf")) if i == 0 else (float("nan"),):
            with pytest.raises(HybridVioError, match="expected a finite number") as err:
                load_edited(tmp_path, with_value(data, key, value), cls)
            assert err.value.key == ".".join(key)


def out_of_range_refusals(path, tmp_path):
    """For each numeric field: the first of -1e9, 1e9, -1, 0 that is refused, and the error (or None)."""
    cls = config_class(path)
    data = load_yaml_mapping(path)
    found = {}
    for key, hint in scalar_fields(cls):
        if hint not in (int, float):
            continue
        found[key] = None
        for value in (-10 ** 9, 10 ** 9, -1, 0):
            try:
                load_edited(tmp_path, with_value(data, key, hint(value)), cls)
            except HybridVioError as err:
                found[key] = (value, err)
                break
    return found


@pytest.mark.parametrize("path", FILES, ids=IDS)
def test_out_of_range_value_is_refused_naming_key_and_range(path, tmp_path):
    found = out_of_range_refusals(path, tmp_path)
    refused = {k: v for k, v in found.items() if v is not None}
    assert refused, f"no numeric field of {path.name} has a range check"
    for key, (value, err) in refused.items():
        name = key[-1]
        assert err.path == str(tmp_path / "edited.yaml")
        # the key: dotted in err.key, or (top level / a check over several fields) by name in the message
        assert name in err.what or err.key == ".".join(key), (key, value, str(err))
        assert RANGE_WORDS.search(err.what) and re.search(r"\d", err.what), (key, value, str(err))


def test_negative_training_seed_is_refused(tmp_path):
    from hybrid_vio.training import TrainConfig, epoch_batches
    path = CONFIGS / "train" / "synthetic_cpu.yaml"
    if not path.is_file():
        pytest.skip("no configs/train/synthetic_cpu.yaml")
    data = with_value(load_yaml_mapping(path), ("seed",), -1)
    try:
        config, _ = load_edited(tmp_path, data, TrainConfig)
    except HybridVioError as err:
        assert "seed" in err.what and RANGE_WORDS.search(err.what) and "0" in err.what
        return
    epoch_batches(100, config.batch_size, config.seed, 0, 0)  # what training does with it first
    pytest.fail("a negative seed was accepted")


# ---------------------------------------------------------------- the loader's own edges (review of 2026-12-24)
@pytest.mark.parametrize("data, says", [
    (b"1: 2\nframe_period_s: 0.1\n", "key '1': unknown key"),  # keys of mixed types: sorted as text
    (b"~: 1\n", "key 'None': unknown key"),
    (b"frame_period_s: 1" + b"0" * 400 + b"\n",
     "key 'frame_period_s': expected a finite number, got a number of 401 digits"),
    (b"source: caf\xe9\n", "timing.yaml:1: not a text file (a byte that is not UTF-8)"),
    ("frame_period_s: 0.1\n".encode("utf-16"), "timing.yaml:1: not a text file"),
])
def test_odd_keys_numbers_and_bytes_are_one_line_errors(tmp_path, data, says):
    from hybrid_vio.datasets.kitti import KittiImuTiming
    path = tmp_path / "timing.yaml"
    path.write_bytes(data)
    with pytest.raises(HybridVioError) as err:
        load_config(path, KittiImuTiming)
    assert says in str(err.value) and str(path) in str(err.value)


def test_a_byte_order_mark_is_read_past(tmp_path):
    from hybrid_vio.datasets.kitti import KittiImuTiming
    from hybrid_vio.formats import read_kitti_poses
    path = tmp_path / "timing.yaml"
    path.write_bytes("\ufeffframe_period_s: 0.1\n".encode())
    assert load_config(path, KittiImuTiming).frame_period_s == 0.1
    path.write_bytes("\ufeffframe_period_s: 0.1\nsource: a\nimage_row_offset: 1\n".encode() + b"\xff\n")
    with pytest.raises(HybridVioError, match=r"timing.yaml:4: not a text file"):  # counted after the mark
        load_config(path, KittiImuTiming)
    poses = tmp_path / "poses.txt"  # the table readers too (a Windows editor's UTF-8)
    poses.write_bytes("\ufeff1 0 0 2 0 1 0 3 0 0 1 4\n".encode())
    assert read_kitti_poses(poses)[0, :3, 3].tolist() == [2.0, 3.0, 4.0]


def test_a_nested_check_and_a_missing_key_are_named_with_file_and_key(tmp_path):
    """A HybridVioError of a nested class's own check (CameraIntrinsics) gets the file and the key from the loader;
    a key without default that is not there is named as missing."""
    from hybrid_vio.config import to_dict
    from hybrid_vio.datasets.kitti import SequenceCalibFile, kitti_calibration
    calib = kitti_calibration("05")
    good = {"camera": to_dict(calib.camera), "T_cam_imu": calib.T_cam_imu.ravel().tolist()}
    path = tmp_path / "calib.yaml"
    bad = dict(good, camera=dict(good["camera"], fx=-1.0))
    path.write_text(yaml.safe_dump(bad))
    with pytest.raises(HybridVioError, match=r"calib.yaml, key 'camera': camera intrinsics must be finite with focal "
                                             r"lengths > 0, got fx -1"):
        load_config(path, SequenceCalibFile)
    path.write_text(yaml.safe_dump({"T_cam_imu": good["T_cam_imu"]}))
    with pytest.raises(HybridVioError, match=r"calib.yaml, key 'camera': missing key \(it has no default\)"):
        load_config(path, SequenceCalibFile)
