"""The bone hierarchy of a subject: bones with labels and parents, and the joints between them.

A skeleton YAML file reads::

    bones:
      - {name: palm, label: 1, parent: null}
      - {name: index_proximal, label: 2, parent: palm, joint: index_mcp}
      ...

Every bone but the root has exactly one joint, to its parent.  The joint's name is the optional
``joint`` key, or else the child bone's name.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from volpipe.io import InputError, atomic_path

__all__ = ["Bone", "Joint", "Skeleton", "read_skeleton", "write_skeleton"]


@dataclass(frozen=True)
class Bone:
    """One rigid bone: its name, its value in label maps, and its parent's name (None: root)."""

    name: str
    label: int
    parent: str | None = None
    joint: str | None = None


@dataclass(frozen=True)
class Joint:
    """The joint between a parent bone and one of its children."""

    name: str
    parent: str
    child: str


@dataclass(frozen=True)
class Skeleton:
    """A validated tree of bones.

    Parameters
    ----------
    bones : sequence of Bone
        The bones, in any order.  Names and labels must be unique, labels positive, there must be
        exactly one root, every parent must be a bone, and there must be no cycle.
    source : str
        Where the skeleton came from, for error messages.
    """

    bones: tuple[Bone, ...]
    source: str = "skeleton"
    _by_name: dict[str, Bone] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        where = self.source
        if not self.bones:
            raise InputError(f"{where}: the skeleton has no bones")
        by_name: dict[str, Bone] = {}
        labels: dict[int, str] = {}
        for b in self.bones:
            if not b.name or not isinstance(b.name, str):
                raise InputError(f"{where}: every bone needs a non-empty string 'name'")
            if b.name in by_name:
                raise InputError(f"{where}: bone name {b.name!r} appears twice")
            if isinstance(b.label, bool) or not isinstance(b.label, int) or b.label <= 0:
                raise InputError(f"{where}: bone {b.name!r} needs a positive integer label, got {b.label!r}")
            if b.label in labels:
                raise InputError(
                    f"{where}: bones {labels[b.label]!r} and {b.name!r} share label {b.label}"
                )
            by_name[b.name] = b
            labels[b.label] = b.name
        roots = [b.name for b in self.bones if b.parent is None]
        if len(roots) != 1:
            raise InputError(
                f"{where}: the skeleton needs exactly one root bone (parent: null); found "
                f"{len(roots)}: {roots}"
            )
        for b in self.bones:
            if b.parent is not None and b.parent not in by_name:
                raise InputError(f"{where}: bone {b.name!r} has unknown parent {b.parent!r}")
        for b in self.bones:
            seen = [b.name]
            cur = b
            while cur.parent is not None:
                cur = by_name[cur.parent]
                if cur.name in seen:
                    raise InputError(f"{where}: the bones {seen} form a cycle")
                seen.append(cur.name)
        joint_names = [j.name for j in _joints(self.bones)]
        dup = {n for n in joint_names if joint_names.count(n) > 1}
        if dup:
            raise InputError(f"{where}: joint names {sorted(dup)} appear twice")
        object.__setattr__(self, "_by_name", by_name)

    # ------------------------------------------------------------------ queries
    @property
    def root(self) -> Bone:
        """The bone without a parent."""
        return next(b for b in self.bones if b.parent is None)

    @property
    def names(self) -> list[str]:
        """Bone names in topological order (parents before children)."""
        return [b.name for b in self.topological()]

    @property
    def labels(self) -> dict[str, int]:
        """Label value per bone name."""
        return {b.name: b.label for b in self.bones}

    def bone(self, name: str) -> Bone:
        """The bone called ``name``."""
        try:
            return self._by_name[name]
        except KeyError:
            raise InputError(f"{self.source}: no bone named {name!r}") from None

    def children(self, name: str) -> list[Bone]:
        """Direct children of bone ``name``, in file order."""
        return [b for b in self.bones if b.parent == name]

    def topological(self) -> list[Bone]:
        """Bones ordered so that every parent comes before its children (file order otherwise)."""
        order: list[Bone] = []
        stack = [self.root]
        while stack:
            b = stack.pop(0)
            order.append(b)
            stack = self.children(b.name) + stack
        return order

    @property
    def joints(self) -> list[Joint]:
        """One joint per non-root bone, in topological order."""
        return _joints(self.topological())

    def joint(self, name: str) -> Joint:
        """The joint called ``name``."""
        for j in self.joints:
            if j.name == name:
                return j
        known = ", ".join(j.name for j in self.joints)
        raise InputError(f"{self.source}: no joint named {name!r} (joints: {known})")

    def to_dict(self) -> dict[str, list[dict[str, object]]]:
        """The YAML/JSON form of the skeleton."""
        out = []
        for b in self.bones:
            d: dict[str, object] = {"name": b.name, "label": b.label, "parent": b.parent}
            if b.joint is not None:
                d["joint"] = b.joint
            out.append(d)
        return {"bones": out}


def _joints(bones: Iterable[Bone]) -> list[Joint]:
    return [
        Joint(name=b.joint or b.name, parent=b.parent, child=b.name)
        for b in bones
        if b.parent is not None
    ]


def read_skeleton(path: str | os.PathLike[str]) -> Skeleton:
    """Read and validate a skeleton YAML file.

    Raises
    ------
    InputError
        If the file is missing, not YAML, or the bones do not form one tree.
    """
    p = Path(path)
    if not p.exists():
        raise InputError(f"skeleton file not found: {p}")
    try:
        data = yaml.safe_load(p.read_text())
    except yaml.YAMLError as exc:
        raise InputError(f"skeleton file {p} is not valid YAML: {exc}") from exc
    if not isinstance(data, dict) or not isinstance(data.get("bones"), list):
        raise InputError(f"skeleton file {p} needs a top-level 'bones' list")
    bones = []
    for i, entry in enumerate(data["bones"]):
        if not isinstance(entry, dict):
            raise InputError(f"skeleton file {p}: bone {i} must be a mapping")
        unknown = set(entry) - {"name", "label", "parent", "joint"}
        if unknown:
            raise InputError(f"skeleton file {p}: bone {i} has unknown keys {sorted(unknown)}")
        if "name" not in entry or "label" not in entry:
            raise InputError(f"skeleton file {p}: bone {i} needs 'name' and 'label'")
        bones.append(
            Bone(
                name=str(entry["name"]),
                label=entry["label"],
                parent=None if entry.get("parent") is None else str(entry["parent"]),
                joint=None if entry.get("joint") is None else str(entry["joint"]),
            )
        )
    return Skeleton(tuple(bones), source=f"skeleton file {p}")


def write_skeleton(skeleton: Skeleton, path: str | os.PathLike[str]) -> Path:
    """Write ``skeleton`` as YAML, atomically."""
    text = yaml.safe_dump(skeleton.to_dict(), sort_keys=False)
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def skeleton_from_records(records: Sequence[dict[str, object]], *, source: str = "skeleton") -> Skeleton:
    """Build a skeleton from ``[{name, label, parent, joint?}, ...]`` records."""
    return Skeleton(
        tuple(
            Bone(name=str(r["name"]), label=int(r["label"]), parent=r.get("parent"),  # type: ignore[arg-type]
                 joint=r.get("joint"))  # type: ignore[arg-type]
            for r in records
        ),
        source=source,
    )
