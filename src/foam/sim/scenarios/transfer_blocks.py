"""Transfer Color Blocks (dual-arm, 8 tasks): the side's arm picks the named block, presents it
in the air between the arms, the other arm takes it from the side, the giver lets go and both
return home, the receiver holding the block.

The scene and its randomization are Pick Color Blocks' (same sampler, so one seed gives the
same blocks in both): the receiver ends at home holding the block exactly as the picking arm
does in Pick, which is the designed ambiguity of spec §3 — only the instruction tells them apart.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from foam.sim.expert import Plan
from foam.sim.handles import Sim
from foam.sim.robot import ARMS
from foam.sim.scenario import Scenario, TaskSpec
from foam.sim.scenarios.pick_blocks import (SEEN_LAYOUT, PickBlocksOptions, block_name, build_blocks, grasp_yaw,
                                            gripping, near, sample_blocks)
from foam.sim.scene import SceneConfig
from foam.sim.skills import (CLOSED, OPEN, Timing, give, go_home, grasp_from_above, nearest_symmetric_yaw, present,
                             receive, wait_for, withdraw)


def other_arm(side: str) -> str:
    return ARMS[1 - ARMS.index(side)]


@dataclass(frozen=True)
class TransferOptions(PickBlocksOptions):
    """Pick Color Blocks' scene plus the handover.

    Attributes:
        handover: where the block's centre is handed over (x, |y| towards the receiver, z) in
            metres: in the middle, in front of the torso, at a height both arms reach from
            the side.
        receive_pitch: downward tilt of the receiver's side approach (rad), which keeps its
            wrist away from the singular straight-arm pose.
        receive_depth: how far short of the block's centre the receiver's tcp stops (m), so
            its palm stays clear of the giver's fingers.
        withdraw: how far the receiver backs out along its tool axis before going home (m).
    """

    handover: tuple[float, float, float] = (0.36, 0.0, 0.25)
    receive_pitch: float = 0.3
    receive_depth: float = 0.004
    withdraw: float = 0.06
    timing: Timing = field(default_factory=lambda: Timing(reach=70, descend=35, grip=20, lift=35, transport=70,
                                                          retreat=30, home=70))


def _target(task: TaskSpec) -> str:
    return block_name(task["side"], task["colour"])


def _lifted(sim: Sim, block: str, options: TransferOptions, scene: SceneConfig) -> bool:
    return sim.body_pos(block)[2] - options.block.half >= scene.surface_height + options.lift_height


def _success(sim: Sim, task: TaskSpec, options: TransferOptions, scene: SceneConfig) -> bool:
    block = _target(task)
    return bool(_lifted(sim, block, options, scene) and gripping(sim, task["receiver"], block, options)
                and not gripping(sim, task["side"], block, options))


def _progress(sim: Sim, task: TaskSpec, options: TransferOptions, scene: SceneConfig) -> int:
    block, giver = _target(task), task["side"]
    if _success(sim, task, options, scene):
        return 4
    if gripping(sim, task["receiver"], block, options):
        return 3
    if gripping(sim, giver, block, options):
        return 2
    return 1 if near(sim, giver, block) else 0


def handover_point(task: TaskSpec, options: TransferOptions) -> np.ndarray:
    x, abs_y, z = options.handover
    return np.array([x, abs_y if task["receiver"] == "left" else -abs_y, z])


def receiver_frame(task: TaskSpec) -> tuple[np.ndarray, np.ndarray]:
    """(approach, clamp): the receiver comes in horizontally from its own side and closes along
    world x, across the faces that the giver's fingers (closing along world y) leave free."""
    approach = np.array([0.0, -1.0 if task["receiver"] == "left" else 1.0])
    return approach, np.array([1.0, 0.0])


def _plan(sim: Sim, task: TaskSpec, options: TransferOptions, scene: SceneConfig) -> Plan:
    giver, receiver, block = task["side"], task["receiver"], _target(task)
    timing = options.timing
    homes = {side: sim.tcp_pose(side) for side in ARMS}
    yaw = grasp_yaw(sim, block, homes[giver][1])
    # Presented with the tool's x along world x (yaw 0 or pi, whichever is the smaller turn):
    # the giver's fingers are then on the block's ±y faces, the ±x faces free for the receiver.
    present_yaw = nearest_symmetric_yaw(0.0, yaw, symmetry=np.pi)
    grasp_height = options.block.grasp_height
    point = handover_point(task, options)

    giver_plan = grasp_from_above(sim.body_pos(block), yaw, grasp_height, timing=timing)
    giver_plan += present(point, present_yaw, grasp_height, timing)
    giver_plan += give(point, present_yaw, grasp_height, timing=timing)
    giver_plan += go_home(*homes[giver], sim.arms[giver].home, OPEN, timing.home)

    approach, clamp = receiver_frame(task)
    receiver_plan = receive(point, approach, clamp, options.receive_pitch, options.receive_depth, timing=timing)
    receiver_plan.append(withdraw(receiver_plan[-1], options.withdraw, timing.retreat))
    receiver_plan += go_home(*homes[receiver], sim.arms[receiver].home, CLOSED, timing.home)

    # The handover's order: the receiver moves in once the block is presented, the giver opens
    # once the receiver has closed, the receiver leaves once the giver's fingers are clear.
    receiver_plan = wait_for(receiver_plan, "receive", giver_plan, "present")
    giver_plan = wait_for(giver_plan, "release", receiver_plan, "grip")
    receiver_plan = wait_for(receiver_plan, "withdraw", giver_plan, "retreat")
    return Plan({giver: giver_plan, receiver: receiver_plan})


SCENARIOS = (
    Scenario(name="transfer_blocks", category="dual_arm", grid={"side": ARMS, "colour": SEEN_LAYOUT},
             derived={"receiver": lambda point: other_arm(point["side"])},
             task_name="transfer_{side}_{colour}_block",
             instruction="Transfer the {side} {colour} block to the {receiver} arm",
             arms="both", options=TransferOptions(), build=build_blocks, sample=sample_blocks, success=_success,
             progress=_progress, plan=_plan),
)
