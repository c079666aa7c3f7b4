"""volpipe.config: schema validation with defaults, clear errors, subject expansion."""

import pytest
import yaml

from volpipe.config import load_config, phantom_defaults, resolve_subjects, validate_config
from volpipe.io import InputError


def test_defaults_filled():
    cfg = validate_config({"subjects": {"p": {"phantom": {}}}})
    assert cfg["results"] == "results"
    assert cfg["subjects"]["p"]["phantom"] == {"preset": "small", "seed": 0, "poses": 5, "voxel_scale": 1,
                                                 "snr": 20, "bias": 0.15}
    assert phantom_defaults() == cfg["subjects"]["p"]["phantom"]
    assert cfg["deform"] == {"blend": "linear", "method": "scan", "engine": "memory"}  # no scheduler; chunks: per method
    assert cfg["weights"]["method"] == "harmonic"
    assert cfg["registration"]["seed"] == 20070101


@pytest.mark.parametrize(
    ("config", "message"),
    [
        ({"subjects": {"p": {"phantom": {}}}, "bogus": 1}, "unknown key.*'bogus'"),
        ({"subjects": {"p": {"phantom": {"preset": "huge"}}}}, "subjects/p/phantom/preset"),
        ({"subjects": {"p": {"phantom": {"voxel_scale": 3}}}}, "subjects/p/phantom/voxel_scale"),
        ({"subjects": {"p": {"phantom": {"snr": 0}}}}, "subjects/p/phantom/snr"),
        ({"subjects": {"p": {"phantom": {"bias": 1}}}}, "subjects/p/phantom/bias"),
        ({"subjects": {"p": {"phantom": {}}}, "deform": {"engine": "gpu"}}, "deform/engine"),
        ({"subjects": {"p": {"phantom": {}}}, "deform": {"chunks": 30}}, "deform/chunks"),
        ({"subjects": {"p": {"phantom": {}}}, "deform": {"method": "newton"}}, "deform/method"),
        ({"subjects": {"p": {"poses": {"a": "x", "b": "y"}, "base_pose": 3, "skeleton": "s"}}},
         "subjects/p/base_pose.*not of type 'string'"),
        ({"subjects": {"p": {"poses": {"a": "x", "b": "y"}, "base_pose": "a"}}}, "'skeleton' is a required"),
        ({"subjects": {"p": {"phantom": {}}}, "weights": {"method": "magic"}}, "weights/method"),
        ({"subjects": {}}, "subjects"),
        ({}, "'subjects' is a required"),
    ],
)
def test_bad_config_names_the_key(config, message):
    with pytest.raises(InputError, match=message):
        validate_config(config)


def test_resolve_phantom_and_scanned_subjects():
    cfg = validate_config({
        "results": "out",
        "subjects": {
            "ph": {"phantom": {"poses": 3}},
            "scan": {"poses": {"open": "a.nii.gz", "fist": "b.nii.gz"}, "base_pose": "open",
                     "skeleton": "s.yaml", "seeds": "seeds.mrk.json"},
        },
    })
    subjects = resolve_subjects(cfg)
    assert list(subjects["ph"].poses) == ["pose0", "pose1", "pose2"]
    assert subjects["ph"].poses["pose1"] == "out/ph/phantom/poses/pose1.nii.gz"
    assert subjects["ph"].other_poses == ["pose1", "pose2"]
    assert subjects["scan"].base_pose == "open"
    assert subjects["scan"].other_poses == ["fist"]


def test_base_pose_must_be_a_pose():
    cfg = validate_config({"subjects": {"s": {"poses": {"a": "x", "b": "y"}, "base_pose": "c",
                                               "skeleton": "k", "seeds": "z"}}})
    with pytest.raises(InputError, match="subjects/s/base_pose 'c'"):
        resolve_subjects(cfg)


def test_subject_needs_labels_or_seeds():
    cfg = validate_config({"subjects": {"s": {"poses": {"a": "x", "b": "y"}, "base_pose": "a",
                                               "skeleton": "k"}}})
    with pytest.raises(InputError, match="bone_labels.*seeds"):
        resolve_subjects(cfg)


def test_duplicate_subject_ids_rejected(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("subjects:\n  a: {phantom: {}}\n  a: {phantom: {seed: 1}}\n")
    with pytest.raises(InputError, match="c.yaml: line 3: key 'a' appears twice"):
        load_config(p)


def test_shipped_config_is_valid():
    from pathlib import Path

    cfg = load_config(Path(__file__).resolve().parents[1] / "config" / "config.yaml")
    assert "phantom" in cfg["subjects"]
    for path in cfg["animations"].values():
        assert yaml.safe_load(Path(Path(__file__).resolve().parents[1] / path).read_text())
