from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from bfm.assets import fetch_assets
from bfm.motion.clip import MotionClip
from bfm.robot import G1, JOINT_NAMES_29, STAND_ROOT_HEIGHT


@pytest.fixture(scope="session")
def assets():
    return fetch_assets()


@pytest.fixture(scope="session")
def kinematics(assets):
    from bfm.kinematics import G1Kinematics

    return G1Kinematics(assets.robot_xml, freeze_wrists=True)


def synthetic_clip(name: str = "synthetic_sway", seconds: float = 2.0, fps: float = 50.0,
                   speed: float = 0.3, yaw_rate: float = 0.2, leg_swing: float = 0.0) -> MotionClip:
    """A small clip built in code: the standing pose walking its root forward while turning, arms swaying;
    with ``leg_swing`` (rad) the hips swing too, one stride a second, the legs in opposition."""
    t = np.arange(int(seconds * fps) + 1) / fps
    yaw = yaw_rate * t
    root_pos = np.stack((speed * t, np.zeros_like(t), np.full_like(t, STAND_ROOT_HEIGHT)), 1)
    root_quat = np.stack((np.cos(yaw / 2), np.zeros_like(t), np.zeros_like(t), np.sin(yaw / 2)), 1)
    joints = np.zeros((len(t), len(JOINT_NAMES_29)))
    joints[:, G1.controlled_in_29] = G1.default_joint_pos
    shoulder = JOINT_NAMES_29.index("left_shoulder_pitch_joint")
    joints[:, shoulder] += 0.3 * np.sin(2 * np.pi * t)
    for side, sign in (("left", 1.0), ("right", -1.0)):
        joints[:, JOINT_NAMES_29.index(f"{side}_hip_pitch_joint")] += sign * leg_swing * np.sin(2 * np.pi * t)
    return MotionClip(name=name, fps=fps, root_pos=root_pos, root_quat=root_quat, joint_pos=joints,
                      source="synthetic")


@pytest.fixture
def clip() -> MotionClip:
    return synthetic_clip()


@pytest.fixture(scope="session")
def train_library(assets):
    from bfm.motion.library import MotionLibrary

    return MotionLibrary.from_split("train")


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    np.random.seed(0)


# --- a real browser: Debian's chromium through playwright -----------------------------------------
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
needs_chromium = pytest.mark.skipif(shutil.which(CHROMIUM) is None and not Path(CHROMIUM).exists(),
                                    reason="Debian chromium is not installed (scripts/setup.sh installs it as root)")


class SlowMachinePages:
    """Pages with a 60 s default wait: the 3D view renders in software on the same two cores as the studio,
    so a panel element can take longer than playwright's 30 s to appear (seen once in a full run)."""

    def __init__(self, chromium):
        self.chromium = chromium

    def new_page(self, **kwargs):
        page = self.chromium.new_page(**kwargs)
        page.set_default_timeout(60_000)
        return page


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        chromium = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield SlowMachinePages(chromium)
        chromium.close()
