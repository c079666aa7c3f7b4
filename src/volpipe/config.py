"""The run configuration: validation against the JSON Schema and expansion of subjects into files.

The schema is ``workflow/schemas/config.schema.yaml``; it fills defaults and rejects unknown keys
and wrong types.  :func:`resolve_subjects` then turns every subject, scanned or phantom, into the
same :class:`Subject` record of input paths, so that the rules never need to know the difference.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from volpipe.io import InputError

__all__ = [
    "SCHEMA_PATH",
    "Subject",
    "load_config",
    "validate_config",
    "resolve_subjects",
    "check_duplicate_keys",
    "phantom_pose_ids",
]

SCHEMA_PATH = Path(__file__).resolve().parent / "config.schema.yaml"


@dataclass(frozen=True)
class Subject:
    """The inputs of one subject, as paths.

    Attributes
    ----------
    id : str
        Subject id (the key under ``subjects``).
    poses : dict of str to str
        Pose id -> scan path.
    base_pose : str
        The pose that is segmented and animated.
    skeleton : str
        Skeleton YAML path.
    bone_labels, landmarks, seeds, truth : str or None
        Optional inputs (label map, skin landmarks, segmentation seeds, ground-truth folder).
    phantom : dict or None
        ``{preset, seed, poses, voxel_scale, snr, bias}`` for a phantom subject, whose files the
        ``make_phantom`` rule writes.
    """

    id: str
    poses: dict[str, str]
    base_pose: str
    skeleton: str
    bone_labels: str | None = None
    landmarks: str | None = None
    seeds: str | None = None
    truth: str | None = None
    phantom: dict[str, Any] | None = None

    @property
    def other_poses(self) -> list[str]:
        """Pose ids other than the base pose, in config order."""
        return [p for p in self.poses if p != self.base_pose]


class _StrictLoader(yaml.SafeLoader):
    """A YAML loader that refuses duplicate keys (plain YAML keeps the last one silently)."""


def _construct_mapping(loader: _StrictLoader, node: yaml.MappingNode, deep: bool = False) -> dict:
    mapping: dict[Any, Any] = {}
    for key_node, value_node in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if key in mapping:
            mark = key_node.start_mark
            raise InputError(
                f"{mark.name}: line {mark.line + 1}: key {key!r} appears twice "
                "(duplicate subject ids or settings are not allowed)"
            )
        mapping[key] = loader.construct_object(value_node, deep=deep)
    return mapping


_StrictLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def check_duplicate_keys(path: str | os.PathLike[str]) -> None:
    """Raise :class:`InputError` if the YAML file ``path`` repeats a key in any mapping."""
    p = Path(path)
    try:
        with open(p) as fh:
            yaml.load(fh, Loader=_StrictLoader)  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError as exc:
        raise InputError(f"config file {p} is not valid YAML: {exc}") from exc


def validate_config(config: Mapping[str, Any], *, source: str = "config") -> dict[str, Any]:
    """Validate ``config`` against the schema with ``snakemake.utils.validate``, filling defaults.

    Parameters
    ----------
    config : mapping
        The configuration as loaded from YAML.
    source : str
        Where it came from, for messages.

    Returns
    -------
    dict
        A validated deep copy with the schema's defaults filled in.

    Raises
    ------
    InputError
        Naming every offending key and the problem (unknown key, wrong type, missing key).
    """
    import copy

    import jsonschema
    from snakemake.utils import validate

    data = copy.deepcopy(dict(config))
    schema = yaml.safe_load(SCHEMA_PATH.read_text())
    errors = sorted(
        jsonschema.Draft202012Validator(schema).iter_errors(data),
        key=lambda e: [str(p) for p in e.absolute_path],
    )
    if errors:
        raise InputError(f"{source}: " + "; ".join(_describe(e) for e in errors[:8]))
    validate(data, str(SCHEMA_PATH), set_default=True)
    return data


def _describe(error: Any) -> str:
    where = "/".join(str(p) for p in error.absolute_path) or "(top level)"
    if error.validator == "additionalProperties":
        return f"unknown key under '{where}': {error.message}"
    return f"key '{where}': {error.message}"


def load_config(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read, check for duplicate keys and validate a config file."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"config file not found: {p}")
    check_duplicate_keys(p)
    data = yaml.safe_load(p.read_text()) or {}
    if not isinstance(data, dict):
        raise InputError(f"config file {p} must hold a mapping")
    return validate_config(data, source=f"config file {p}")


def phantom_defaults() -> dict[str, Any]:
    """The schema's default of every key of a phantom subject (``preset``, ``seed``, ``poses``,
    ``voxel_scale``, ``snr``, ``bias``)."""
    return validate_config({"subjects": {"p": {"phantom": {}}}})["subjects"]["p"]["phantom"]


def phantom_pose_ids(n_poses: int) -> list[str]:
    """The pose ids of a phantom with ``n_poses`` poses (the first is the base pose)."""
    return [f"pose{i}" for i in range(n_poses)]


def resolve_subjects(config: Mapping[str, Any]) -> dict[str, Subject]:
    """Turn the validated ``subjects`` section into :class:`Subject` records.

    Phantom subjects point at the files the ``make_phantom`` rule writes under
    ``<results>/<subject>/phantom/``.

    Raises
    ------
    InputError
        If a base pose is not among the poses.
    """
    results = str(config.get("results", "results"))
    out: dict[str, Subject] = {}
    for sid, entry in config["subjects"].items():
        if "phantom" in entry:
            ph = dict(entry["phantom"])
            root = f"{results}/{sid}/phantom"
            poses = {p: f"{root}/poses/{p}.nii.gz" for p in phantom_pose_ids(int(ph["poses"]))}
            out[sid] = Subject(
                id=sid,
                poses=poses,
                base_pose="pose0",
                skeleton=f"{root}/skeleton.yaml",
                landmarks=f"{root}/landmarks.mrk.json",
                seeds=f"{root}/seeds.mrk.json",
                truth=f"{root}/truth",
                phantom=ph,
            )
            continue
        poses = {str(k): str(v) for k, v in entry["poses"].items()}
        base = str(entry["base_pose"])
        if base not in poses:
            raise InputError(
                f"config: subjects/{sid}/base_pose {base!r} is not one of its poses {list(poses)}"
            )
        if not entry.get("bone_labels") and not entry.get("seeds"):
            raise InputError(
                f"config: subjects/{sid} needs 'bone_labels' (a label map) or 'seeds' "
                "(a .mrk.json of seed points) to segment its bones"
            )
        out[sid] = Subject(
            id=sid,
            poses=poses,
            base_pose=base,
            skeleton=str(entry["skeleton"]),
            bone_labels=entry.get("bone_labels"),
            landmarks=entry.get("landmarks"),
            seeds=entry.get("seeds"),
            truth=entry.get("truth"),
        )
    return out
