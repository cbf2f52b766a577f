"""Human motion to the G1: the paper's two-stage retargeting (shape, then motion) for human captures.

``retarget_bvh(path_or_bytes, config) -> (MotionClip, RetargetReport)`` is the entry point; see
docs/retargeting.md for the method, the choices where the paper is vague, and measured numbers.
"""

from bfm.retarget.bvh import Bvh, BvhError, parse_bvh
from bfm.retarget.human import HumanMotion, from_bvh
from bfm.retarget.motion import MotionWeights
from bfm.retarget.pipeline import RetargetConfig, retarget_bvh, retarget_human
from bfm.retarget.report import RetargetReport
from bfm.retarget.skeletons import SKELETONS, LinkMatch, SkeletonMap

__all__ = [
    "Bvh", "BvhError", "HumanMotion", "LinkMatch", "MotionWeights", "RetargetConfig", "RetargetReport",
    "SKELETONS", "SkeletonMap", "from_bvh", "parse_bvh", "retarget_bvh", "retarget_human",
]
