"""Copies of some streams in standard schemas, so a recording opens usefully in rerun and
Foxglove without our code (both decode protobuf; neither decodes `htd-wire/1`).

The schemas come from the `foxglove-schemas-protobuf` package (imported only when a copy
is enabled). Each copy is a channel of its own, message and schema encoding `protobuf`,
schema data a serialized `FileDescriptorSet`, with the same log_time, publish_time and
sequence as the bus message it copies. The protobuf `timestamp` is the sim stamp.

| bus key (suffix)          | topic                         | schema               | option |
|---------------------------|-------------------------------|----------------------|--------|
| camera/<name>             | /foxglove/camera/<name>       | foxglove.RawImage    | images |
| state/joints              | /foxglove/joint_states        | foxglove.JointStates | state  |
| state/base                | /foxglove/base_pose           | foxglove.PoseInFrame | state  |
| sense/hand_force/<side>   | /foxglove/sense/hand_force/<side>   | foxglove.JointStates | state  |
| episode                   | /foxglove/episode             | foxglove.Log         | state  |
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

from common.messages import BaseState, EpisodeEvent, HandForce, Image, JointState
from common.robot import BODY_JOINTS, HAND_ACTUATORS, HAND_JOINTS
from common.wire import Message, text

PROTOBUF = "protobuf"


class StandardCopy(NamedTuple):
    topic: str
    schema_name: str  # the protobuf full name, e.g. foxglove.RawImage
    payload: bytes


def file_descriptor_set(message_type: Any) -> bytes:
    """The serialized FileDescriptorSet of a protobuf message class and its imports."""
    from google.protobuf.descriptor_pb2 import FileDescriptorSet

    fds = FileDescriptorSet()
    seen: set[str] = set()

    def add(fd: Any) -> None:
        for dep in fd.dependencies:
            if dep.name not in seen:
                seen.add(dep.name)
                add(dep)
        fd.CopyToProto(fds.file.add())

    seen.add(message_type.DESCRIPTOR.file.name)
    add(message_type.DESCRIPTOR.file)
    return bytes(fds.SerializeToString())


class StandardStreams:
    """Turns bus messages into standard-schema copies (`convert`), per the table above."""

    def __init__(self, images: bool = True, state: bool = True) -> None:
        self.images = images
        self.state = state
        self.types: dict[str, Any] = {}  # schema name -> protobuf class, for registration
        self._by_suffix: dict[str, Callable[[str, Message], StandardCopy] | None] = {}
        if images:
            from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

            self._RawImage = RawImage
            self.types["foxglove.RawImage"] = RawImage
        if state:
            from foxglove_schemas_protobuf.JointState_pb2 import JointState as PbJoint
            from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
            from foxglove_schemas_protobuf.Log_pb2 import Log
            from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

            self._JointStates, self._PbJoint = JointStates, PbJoint
            self._PoseInFrame, self._Log = PoseInFrame, Log
            self.types |= {
                "foxglove.JointStates": JointStates,
                "foxglove.PoseInFrame": PoseInFrame,
                "foxglove.Log": Log,
            }

    @property
    def enabled(self) -> bool:
        return self.images or self.state

    def wants(self, suffix: str, cls: type[Message]) -> bool:
        """Whether messages of `cls` on `suffix` get a copy (cached per suffix)."""
        if suffix not in self._by_suffix:
            self._by_suffix[suffix] = self._converter(suffix, cls)
        return self._by_suffix[suffix] is not None

    def convert(self, suffix: str, msg: Message) -> StandardCopy | None:
        conv = self._by_suffix.get(suffix) if self.wants(suffix, type(msg)) else None
        return conv(suffix, msg) if conv is not None else None

    def _converter(
        self, suffix: str, cls: type[Message]
    ) -> Callable[[str, Message], StandardCopy] | None:
        group = suffix.split("/", 1)[0]
        if self.images and group == "camera" and cls is Image:
            return self._image
        if not self.state:
            return None
        if suffix == "state/joints" and cls is JointState:
            return self._joints
        if suffix == "state/base" and cls is BaseState:
            return self._base
        if suffix.startswith("sense/hand_force/") and cls is HandForce:
            return self._hand_force
        if suffix == "episode" and cls is EpisodeEvent:
            return self._episode
        return None

    # -- converters --------------------------------------------------------------------

    def _stamp(self, pb: Any, sim_ns: int) -> None:
        pb.timestamp.seconds, pb.timestamp.nanos = divmod(sim_ns, 1_000_000_000)

    def _image(self, suffix: str, msg: Message) -> StandardCopy:
        assert isinstance(msg, Image)
        h, w, _ = msg.rgb.shape
        pb = self._RawImage(
            frame_id=suffix.split("/", 1)[1],
            width=w,
            height=h,
            encoding="rgb8",
            step=w * 3,
            data=msg.rgb.tobytes(),
        )
        self._stamp(pb, msg.sim_ns)
        return StandardCopy(f"/foxglove/{suffix}", "foxglove.RawImage", pb.SerializeToString())

    def _joint_states(self, names: tuple[str, ...], q: Any, dq: Any, tau: Any) -> Any:
        pb = self._JointStates()
        for i, name in enumerate(names):
            j = pb.joints.add(name=name)
            if q is not None:
                j.position = float(q[i])
            if dq is not None:
                j.velocity = float(dq[i])
            j.effort = float(tau[i])
        return pb

    def _joints(self, suffix: str, msg: Message) -> StandardCopy:
        assert isinstance(msg, JointState)
        pb = self._joint_states(BODY_JOINTS + HAND_JOINTS, msg.q, msg.dq, msg.tau)
        self._stamp(pb, msg.sim_ns)
        payload = pb.SerializeToString()
        return StandardCopy("/foxglove/joint_states", "foxglove.JointStates", payload)

    def _hand_force(self, suffix: str, msg: Message) -> StandardCopy:
        assert isinstance(msg, HandForce)
        pb = self._joint_states(HAND_ACTUATORS, None, None, msg.force)
        self._stamp(pb, msg.sim_ns)
        return StandardCopy(f"/foxglove/{suffix}", "foxglove.JointStates", pb.SerializeToString())

    def _base(self, suffix: str, msg: Message) -> StandardCopy:
        assert isinstance(msg, BaseState)
        pb = self._PoseInFrame(frame_id="world")
        pos, quat = msg.pos, msg.quat  # quat w x y z
        pb.pose.position.x, pb.pose.position.y, pb.pose.position.z = map(float, pos)
        o = pb.pose.orientation
        o.w, o.x, o.y, o.z = map(float, quat)
        self._stamp(pb, msg.sim_ns)
        return StandardCopy("/foxglove/base_pose", "foxglove.PoseInFrame", pb.SerializeToString())

    def _episode(self, suffix: str, msg: Message) -> StandardCopy:
        assert isinstance(msg, EpisodeEvent)
        what = "start" if int(msg.event) == 0 else "stop"
        line = f"episode {int(msg.episode)} {what}: task={text(msg.task)} seed={int(msg.seed)}"
        if what == "stop":
            line += (
                f" success={bool(msg.success)} score={float(msg.score):.3f} "
                f"reason={text(msg.reason)}"
            )
        pb = self._Log(level=self._Log.INFO, message=line, name="episode")
        self._stamp(pb, msg.sim_ns)
        return StandardCopy("/foxglove/episode", "foxglove.Log", pb.SerializeToString())
