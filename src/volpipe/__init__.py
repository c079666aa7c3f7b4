"""volpipe: animatable volumes from MRI scans of an articulated body part in a few poses.

An implementation of Rhee, Lewis, Neumann & Nayak, *Soft-tissue Deformation for In Vivo Volume
Animation* (2007): bone segmentation, per-bone rigid registration, joint fitting, per-voxel
skinning weights, volume skeletal-subspace deformation and direct volume rendering.
"""

from volpipe.io import SPACE, InputError
from volpipe.skeleton import Bone, Joint, Skeleton, read_skeleton

__version__ = "0.1.0"

__all__ = ["SPACE", "InputError", "Bone", "Joint", "Skeleton", "read_skeleton", "__version__"]
