"""Synthetic episodes written as the recorder writes them (common/mcap_format.py), for tests,
`htd bench train` and `htd train synth`.

The streams come at the sim's real rates on the 200 Hz lockstep grid: state and senses at
50 Hz, cameras at 30 Hz, commands at 30 Hz (a commander at the policy rate), and the
episode's start/stop events. Their values follow one smooth random "task phase" per
episode, so that the future commands can be predicted from the current observation.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
from mcap.writer import CompressionType, Writer

from common import messages as m
from common.clock import Schedule
from common.g1.rates import PHYSICS_HZ, PHYSICS_STEP_NS
from common.mcap_format import MESSAGE_ENCODING, SCHEMA_ENCODING, schema_bytes
from common.robot import N_BODY, N_HAND_ACT, N_JOINTS, N_TAXELS, ROBOT
from common.wire import Message


class EpisodeWriter:
    """One MCAP episode file following the storage contract: one channel per key (topic =
    the full key), schema = schema_bytes(type), messages = the exact wire bytes,
    log_time = wall stamp, publish_time = sim stamp, sequence = per-key counter."""

    def __init__(self, path: str | os.PathLike[str], robot: str = ROBOT) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        self._writer = Writer(self._file, compression=CompressionType.ZSTD)
        self._writer.start(profile="htd", library="htd-training-synthetic")
        self._robot = robot
        self._schemas: dict[type[Message], int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}

    def write(self, topic: m.Topic, msg: Message, sim_ns: int, wall_ns: int | None = None) -> None:
        cls = type(msg)
        if cls not in self._schemas:
            self._schemas[cls] = self._writer.register_schema(
                cls.__name__, SCHEMA_ENCODING, schema_bytes(cls)
            )
        key = f"htd/{self._robot}/{topic.suffix}"
        if key not in self._channels:
            self._channels[key] = self._writer.register_channel(
                key, MESSAGE_ENCODING, self._schemas[cls]
            )
            self._seq[key] = 0
        seq = self._seq[key]
        self._seq[key] += 1
        wall = time.time_ns() if wall_ns is None else wall_ns
        self._writer.add_message(
            self._channels[key], wall, msg.encode(seq, sim_ns, wall), sim_ns, seq & 0xFFFFFFFF
        )

    def metadata(self, name: str, data: dict[str, str]) -> None:
        self._writer.add_metadata(name, data)

    def close(self) -> None:
        self._writer.finish()
        self._file.close()

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(
        self, t: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def _phase(rng: np.random.Generator, n: int) -> Any:
    """A smooth random signal in about [-1, 1]: a sum of 3 sinusoids of 0.1..0.6 Hz."""
    f = rng.uniform(0.1, 0.6, (3, n))
    p = rng.uniform(0, 2 * np.pi, (3, n))
    a = rng.uniform(0.2, 0.5, (3, n))
    return lambda t: (a * np.sin(2 * np.pi * f * t + p)).sum(axis=0)


def _image(t: float, cam: int, hw: tuple[int, int], phase: float) -> np.ndarray:
    """A frame with a blob that moves with the task phase; each camera sees it differently."""
    h, w = hw
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    cy = h * (0.5 + 0.35 * np.sin(phase + cam))
    cx = w * (0.5 + 0.35 * np.cos(phase * 1.3 + cam))
    blob = np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (0.02 * h * w))
    rgb = np.stack([blob, 0.5 * blob + 0.2 * xx / w, 0.3 + 0.2 * yy / h], axis=-1)
    return (np.clip(rgb, 0, 1) * 255).astype(np.uint8)


def write_synthetic_episode(
    path: str | os.PathLike[str],
    seed: int = 0,
    seconds: float = 4.0,
    camera_hw: tuple[int, int] = (60, 80),
    cmd_hz: float = 30.0,
    state_hz: float = 50.0,
    camera_hz: float = 30.0,
    task: str = "synthetic",
) -> Path:
    """Write one plausible episode of `seconds` sim time to `path`."""
    rng = np.random.default_rng(seed)
    phase = _phase(rng, 8)
    wall0 = 1_700_000_000_000_000_000 + seed * 10**12
    steps = int(round(seconds * PHYSICS_HZ))
    rates = {"state": state_hz, "cam": camera_hz, "cmd": cmd_hz}
    sched = {k: Schedule(hz, PHYSICS_HZ) for k, hz in rates.items()}
    q_arm0 = rng.uniform(-0.3, 0.3, N_BODY)
    with EpisodeWriter(path) as w:
        ev = dict(task=task.encode(), seed=seed, episode=seed)
        w.write(m.EPISODE, m.EpisodeEvent(event=0, **ev), 0, wall0)
        for s in range(steps + 1):
            t = s / PHYSICS_HZ
            sim_ns, wall = s * PHYSICS_STEP_NS, wall0 + s * PHYSICS_STEP_NS
            c = phase(t)  # the commanded phase now
            lag = phase(max(0.0, t - 0.1))  # the body follows 0.1 s behind
            if sched["cmd"].is_tick(s):
                _write_commands(w, c, sim_ns, wall + 1_000_000)
            if sched["state"].is_tick(s):
                _write_state(w, lag, q_arm0, sim_ns, wall + 300_000)
            if sched["cam"].is_tick(s):
                for i, topic in enumerate(m.CAMERAS):
                    rgb = _image(t, i, camera_hw, float(lag[0] * 3))
                    w.write(topic, m.Image(rgb=rgb), sim_ns, wall + 4_000_000)
        grasp = float(phase(seconds)[3] > 0)
        end = dict(success=int(grasp), score=grasp, reason=b"done")
        w.write(m.EPISODE, m.EpisodeEvent(event=1, **ev, **end), steps * PHYSICS_STEP_NS)
        meta = {"task": task, "seed": str(seed), "episode": str(seed), "complete": "true"}
        meta.update(success=str(bool(grasp)).lower(), score=repr(grasp), reason="done")
        w.metadata("episode", meta)  # as the recorder writes it
    return Path(path)


def _write_commands(w: EpisodeWriter, c: np.ndarray, sim_ns: int, wall: int) -> None:
    body = m.BodyCommand(vel=0.3 * c[:3], rpy=0.2 * c[3:6], height=0.7 + 0.05 * c[6])
    angles = 0.5 * c[[0, 1]]
    quat = np.stack([np.cos(angles / 2), np.zeros(2), np.sin(angles / 2), np.zeros(2)], axis=1)
    pos = np.stack([[0.3, 0.2, 0.1], [0.3, -0.2, 0.1]]) + 0.05 * c[[2, 3]][:, None]
    wrist = m.WristCommand(pos=pos, quat=quat)
    grid = np.linspace(0, 0.1, m.N_KEYPOINTS * 3).reshape(m.N_KEYPOINTS, 3)
    hand = m.HandCommand(keypoints=np.stack([grid * (1 + 0.3 * c[4]), grid * (1 + 0.3 * c[5])]))
    w.write(m.CMD_BODY, body, sim_ns, wall)
    w.write(m.CMD_WRIST, wrist, sim_ns, wall)
    w.write(m.CMD_HAND, hand, sim_ns, wall)


def _write_state(w: EpisodeWriter, c: np.ndarray, q0: np.ndarray, sim_ns: int, wall: int) -> None:
    q = np.zeros(N_JOINTS)
    q[:N_BODY] = q0 + 0.2 * np.resize(c, N_BODY)
    q[N_BODY:] = 0.6 + 0.5 * np.resize(c[4:6], N_JOINTS - N_BODY)
    w.write(m.JOINTS, m.JointState(q=q, dq=np.gradient(q), tau=0.1 * q), sim_ns, wall)
    base = m.BaseState(
        pos=[0.0, 0.0, 0.75],
        quat=[1.0, 0, 0, 0],
        ang_vel=0.1 * c[:3],
        gravity=[0.05 * c[3], 0.05 * c[4], -1.0],
        torso_quat=[1.0, 0, 0, 0],
    )
    w.write(m.BASE, base, sim_ns, wall)
    for side, (tt, ft) in enumerate(
        ((m.TACTILE_LEFT, m.HAND_FORCE_LEFT), (m.TACTILE_RIGHT, m.HAND_FORCE_RIGHT))
    ):
        press = max(0.0, float(c[4 + side]))  # contact while the phase is positive
        counts = np.zeros(N_TAXELS)
        counts[555:740] = 4095 * min(1.0, press) * np.linspace(0.2, 1.0, 185)  # index finger
        counts[950:] = 2000 * min(1.0, press)  # palm
        w.write(tt, m.Tactile(counts=counts.astype(np.uint16)), sim_ns, wall)
        w.write(ft, m.HandForce(force=np.full(N_HAND_ACT, 2.0 * press)), sim_ns, wall)


def write_synthetic_dataset(
    folder: str | os.PathLike[str], episodes: int = 4, seconds: float = 4.0, **kw: Any
) -> list[Path]:
    """`episodes` files ep_000.mcap, ... under `folder` (seeds 0, 1, ...)."""
    return [
        write_synthetic_episode(Path(folder) / f"ep_{i:03d}.mcap", seed=i, seconds=seconds, **kw)
        for i in range(episodes)
    ]


def tiny_model() -> dict[str, Any]:
    """ModelConfig overrides for a ~0.3 M-parameter model (tests and smoke runs)."""
    return dict(
        horizon=8,
        d_model=32,
        n_heads=4,
        d_ffn=64,
        enc_layers=1,
        dec_layers=1,
        image_hw=(32, 32),
        backbone_stages=1,
        latent_dim=8,
        tactile_channels=4,
        tokens_head=2,
        tokens_wrist=1,
        tokens_proprio=1,
        tokens_force=1,
        tokens_tactile=1,
        out_tokens_wrist=1,
        out_tokens_torso=1,
        out_tokens_base=1,
        out_tokens_hand=1,
    )
