"""volpipe.skeleton: one tree of bones, with errors that name the problem."""

import pytest

from volpipe.io import InputError
from volpipe.skeleton import Bone, Skeleton, read_skeleton, write_skeleton


def _hand():
    return Skeleton((
        Bone("palm", 1),
        Bone("index_proximal", 2, "palm", "index_mcp"),
        Bone("index_middle", 3, "index_proximal"),
        Bone("thumb", 4, "palm"),
    ))


def test_topology_and_joints():
    s = _hand()
    assert s.root.name == "palm"
    assert s.names[0] == "palm"
    assert s.names.index("index_proximal") < s.names.index("index_middle")
    assert [j.name for j in s.joints] == ["index_mcp", "index_middle", "thumb"]
    assert s.joint("index_mcp").child == "index_proximal"


@pytest.mark.parametrize(
    ("bones", "message"),
    [
        ((Bone("a", 1), Bone("b", 2)), "exactly one root"),
        ((Bone("a", 1), Bone("b", 2, "zz")), "unknown parent 'zz'"),
        ((Bone("a", 1), Bone("b", 2, "c"), Bone("c", 3, "b")), "cycle"),
        ((Bone("a", 1), Bone("a", 2, "a")), "appears twice"),
        ((Bone("a", 1), Bone("b", 1, "a")), "share label 1"),
        ((Bone("a", 0),), "positive integer label"),
        ((), "no bones"),
    ],
)
def test_invalid_skeletons(bones, message):
    with pytest.raises(InputError, match=message):
        Skeleton(bones)


def test_yaml_round_trip(tmp_path):
    p = write_skeleton(_hand(), tmp_path / "s.yaml")
    back = read_skeleton(p)
    assert back.to_dict() == _hand().to_dict()


def test_yaml_errors_name_the_file(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("bones:\n  - {name: a, label: 1, parent: null, colour: red}\n")
    with pytest.raises(InputError, match="bad.yaml.*unknown keys"):
        read_skeleton(p)
    p.write_text("bones: [")
    with pytest.raises(InputError, match="bad.yaml.*not valid YAML"):
        read_skeleton(p)
    with pytest.raises(InputError, match="not found"):
        read_skeleton(tmp_path / "none.yaml")
