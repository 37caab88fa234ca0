"""One process's rollouts of a checkpoint in the simulator.

``Roller(settings)`` loads the policy once, keeps one env per task and the goal provider, and
``run(job)`` rolls out one ``EpisodeJob`` into its record (success, steps, progress, why a
failure failed, the video). ``foam.evaluate`` plans the jobs and spreads them over worker
processes; ``foam.evaluate.policy_runner`` hands a Roller to other loops (``foam deploy``).
"""

from __future__ import annotations

import contextlib
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from foam.data.episode import GOAL_CAMERA
from foam.errors import InputFileError
from foam.goal.providers import GoalProvider, NoGoal
from foam.sim.disturbance import Disturbance

logger = logging.getLogger(__name__)

__all__ = ["INSTRUCTIONS_FILE", "EpisodeJob", "Roller", "RolloutSettings", "load_instructions"]

# The instruction table inside a checkpoint folder (written by the trainer with
# InstructionTable.save); without it instructions are embedded on the fly.
INSTRUCTIONS_FILE = "instructions.safetensors"
# Disturbance randomness is drawn from (episode seed, this stream), apart from the env's own.
DISTURBANCE_STREAM = 0xD157
VIDEO_FOLDER = "videos"
VIDEO_MIN_HEIGHT = 240


@dataclass(frozen=True)
class EpisodeJob:
    """One rollout: ``trial`` of ``task`` from ``seed``; ``video`` records it as mp4."""

    task: str
    trial: int
    seed: int
    video: bool = False


@dataclass(frozen=True)
class RolloutSettings:
    """What every worker needs (picklable)."""

    checkpoint: Path
    goal: GoalProvider
    disturbance: Disturbance | None
    agg_range: int
    agg_lambda: float
    query_every: int
    max_steps: int
    render_size: tuple[int, int] | None
    bf16: bool
    device: str
    threads: int
    video_dir: Path | None
    video_suffix: str


def load_instructions(checkpoint: Path):
    from foam.policy.language import InstructionTable

    path = checkpoint / INSTRUCTIONS_FILE
    if path.is_file():
        return InstructionTable.load(path)
    logger.info("%s has no %s: instructions are embedded on the fly", checkpoint, INSTRUCTIONS_FILE)
    return InstructionTable()  # embeds each instruction on first lookup


class Roller:
    """One process's policy, envs and goal provider; ``run(job)`` is one episode's record."""

    def __init__(self, settings: RolloutSettings):
        import torch

        from foam.policy.aggregation import TemporalAggregator
        from foam.policy.policy import FoamPolicy
        from foam.runtime import keep_freed_memory

        keep_freed_memory()
        self.settings = settings
        self.torch = torch
        self.device = torch.device(settings.device)
        self.policy = FoamPolicy.from_pretrained(settings.checkpoint, device=self.device).eval()
        if settings.bf16:
            self.policy.cast_matmul_weights(torch.bfloat16)  # same actions, no per-query casts
        config = self.policy.config
        self.features = config.features
        self.render_size = settings.render_size or self.features.image_size
        self.uses_goal = config.goal_image
        self.goal = settings.goal if self.uses_goal else NoGoal()
        self.instructions = (load_instructions(settings.checkpoint) if config.uses_language
                             else None)
        self.aggregator = TemporalAggregator(
            self.features.chunk_size, self.features.action_dim, settings.agg_range,
            settings.agg_lambda, settings.query_every)
        self.envs: dict[str, Any] = {}

    def env(self, task: str):
        if task not in self.envs:
            from foam.sim.env import FoamEnv
            from foam.sim.registry import get_scenario, get_task

            scene = get_scenario(get_task(task).scenario).scene
            if self.settings.disturbance is not None:
                scene = self.settings.disturbance.scene(scene)
            self.envs[task] = FoamEnv(task, image_size=self.render_size,
                                      cameras=self.features.cameras,
                                      max_steps=self.settings.max_steps, scene=scene)
        return self.envs[task]

    def close(self) -> None:
        for env in self.envs.values():
            env.close()
        self.goal.close()

    # The policy's view of an observation: frames resized exactly as training resized them.
    def _pixels(self, frame: np.ndarray, camera: str = GOAL_CAMERA):
        from foam.data.dataset import camera_view

        resized = camera_view(frame[None], camera, self.features.image_size, self.features.crop)[0]
        return self.torch.from_numpy(resized).permute(2, 0, 1).float().div_(255.0)

    def _autocast(self):
        if self.settings.bf16:
            return self.torch.autocast(self.device.type, dtype=self.torch.bfloat16)
        return contextlib.nullcontext()

    def episode_inputs(self, instruction: str, goal: np.ndarray | None,
                       first_frame: np.ndarray | None = None) -> dict[str, Any]:
        """What stays fixed for a rollout: the instruction embedding and the encoded goal.
        ``first_frame`` is the rollout's first head frame, the goal's reference for a policy
        trained with ``features.goal_difference``."""
        inputs = {}
        if self.instructions is not None:
            embedding = np.asarray(self.instructions[instruction], dtype=np.float32)
            inputs["instruction_embedding"] = self.torch.from_numpy(embedding)[None].to(self.device)
        if self.uses_goal:
            goal_pixels = self._pixels(goal)
            if self.features.goal_difference:
                from foam.data.dataset import goal_difference

                if first_frame is None:
                    raise ValueError("this policy takes its goal as a difference from the first "
                                     "head frame: pass first_frame")
                goal_pixels = goal_difference(goal_pixels, self._pixels(first_frame))
            goal_batch = {**inputs, "goal_image": goal_pixels[None].to(self.device)}
            with self.torch.inference_mode(), self._autocast():
                inputs["goal_tokens"] = self.policy.encode_goal(goal_batch)
        return inputs

    def predict(self, observation: dict[str, Any], inputs: dict[str, Any]) -> np.ndarray:
        torch = self.torch
        frames = observation["images"]
        images = torch.stack([self._pixels(frames[camera], camera)
                              for camera in self.features.cameras])
        batch = {"images": images[None].to(self.device),
                 "qpos": torch.from_numpy(observation["qpos"])[None].to(self.device)}
        if "instruction_embedding" in inputs:
            batch["instruction_embedding"] = inputs["instruction_embedding"]
        with torch.inference_mode(), self._autocast():
            chunk = self.policy.predict_chunk(batch, goal_tokens=inputs.get("goal_tokens"))
        return chunk[0].cpu().numpy()

    def _frame(self, observation, goal, instruction: str, step: int, success: bool) -> np.ndarray:
        from foam.video import compose_rollout_frame

        camera = "head" if "head" in self.features.cameras else self.features.cameras[0]
        view = observation["images"][camera]
        # Small renders (96x128 policies) are enlarged by whole pixels so the text stays legible.
        scale = -(-VIDEO_MIN_HEIGHT // view.shape[0])
        if scale > 1:
            if goal is not None and goal.shape == view.shape:
                goal = goal.repeat(scale, axis=0).repeat(scale, axis=1)
            view = view.repeat(scale, axis=0).repeat(scale, axis=1)
        return compose_rollout_frame(view, goal, instruction, step, success)

    def run(self, job: EpisodeJob) -> dict[str, Any]:
        from foam.video import VideoWriter

        record: dict[str, Any] = {
            "task": job.task, "seed": job.seed, "success": False, "trial": job.trial, "steps": 0,
            "steps_to_success": None, "final_progress": 0, "max_progress": 0, "reason": "",
        }
        writer = None
        if job.video and self.settings.video_dir is not None:
            name = f"{job.task}_seed{job.seed}{self.settings.video_suffix}.mp4"
            writer = VideoWriter(self.settings.video_dir / name)
        try:
            self._rollout(job, record, writer)
        except InputFileError:  # a damaged input (a goal episode) fails every later rollout too
            if writer is not None:
                writer.discard()
            raise
        except Exception as error:  # a crashed rollout is a failed episode; the run goes on
            record["success"] = False
            record["reason"] = (f"rollout raised {type(error).__name__} at step "
                                f"{record['steps']}: {error}")
            logger.warning("%s seed %d: %s", job.task, job.seed, record["reason"], exc_info=True)
        if writer is not None:
            if writer.frames_written:
                record["video"] = f"{VIDEO_FOLDER}/{writer.close().name}"
            else:
                writer.discard()
        return record

    def _rollout(self, job: EpisodeJob, record: dict[str, Any], writer) -> None:
        settings = self.settings
        env = self.env(job.task)
        observation, info = env.reset(seed=job.seed)
        instruction = env.unwrapped.task.instruction
        goal = self.goal.goal_for(env, job.seed)
        record.update(self.goal.episode_info(env, job.seed))
        if self.uses_goal and goal is None:
            raise ValueError(f"goal provider {self.goal.name!r} gave no goal image for a "
                             "goal-conditioned policy")
        inputs = self.episode_inputs(instruction, goal, observation["images"].get(GOAL_CAMERA))
        disturbance = None
        if settings.disturbance is not None:
            rng = np.random.default_rng([job.seed, DISTURBANCE_STREAM])
            disturbance = settings.disturbance.start(env, rng)
        self.aggregator.reset()
        if writer is not None:
            writer.write(self._frame(observation, goal, instruction, 0, False))
        try:
            for step in range(settings.max_steps):
                if disturbance is not None:
                    disturbance.before_step(step, info)
                if self.aggregator.needs_query(step):
                    self.aggregator.add(self.predict(observation, inputs), step)
                observation, _, _, truncated, info = env.step(self.aggregator.action(step))
                record["steps"] = step + 1
                record["final_progress"] = int(info["progress"])
                record["max_progress"] = max(record["max_progress"], record["final_progress"])
                if writer is not None:
                    writer.write(self._frame(observation, goal, instruction, step + 1,
                                             info["success"]))
                if info["unstable"]:
                    record["reason"] = f"physics became unstable at step {step + 1}"
                    return
                if info["success"]:
                    record["success"], record["steps_to_success"] = True, step + 1
                    return
                if truncated:
                    break
            record["reason"] = (f"not solved in {record['steps']} steps (progress stage "
                                f"{record['final_progress']} of 4, best {record['max_progress']})")
        finally:
            if disturbance is not None:
                record["disturbance"] = disturbance.record()
