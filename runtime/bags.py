"""ROS recordings in and out, with ``rosbags`` (pure Python; no ROS installation): ROS 2 bags (a folder with
``metadata.yaml``, sqlite3 or MCAP storage) and ROS 1 ``.bag`` files.

In: every ``sensor_msgs/PointCloud2`` on a topic, decoded from its own field layout
(:mod:`tadp.core.cloud_formats.pointcloud2`). Out: a bag of the same kind (ROS 2 in the input's storage, or
ROS 1) holding, on the input's log times and with its header (stamp, ``frame_id``), the detections as
``visualization_msgs/MarkerArray`` (RViz and Foxglove draw it with no plugin) and as
``vision_msgs/Detection3DArray`` (the perception stack's message; its definitions are registered from the
interface text below, since rosbags' stores do not ship it).

``rosbags`` is imported on first use: ``pip install 'tadp[ros]'``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from tadp.core.pictures import CLASS_COLOURS

__all__ = ["BagError", "CloudMessage", "is_bag", "bag_kind", "read_cloud_messages", "BagWriter",
           "VISION_MSGS", "MARKERS_TOPIC", "DETECTIONS_TOPIC", "build_message"]

MARKERS_TOPIC = "/tadp/markers"
DETECTIONS_TOPIC = "/tadp/detections"
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"

# vision_msgs 4 (ROS 2 Humble and later), as its interface files define it.
VISION_MSGS = {
    "vision_msgs/msg/ObjectHypothesis": "string class_id\nfloat64 score\n",
    "vision_msgs/msg/ObjectHypothesisWithPose": (
        "vision_msgs/ObjectHypothesis hypothesis\ngeometry_msgs/PoseWithCovariance pose\n"),
    "vision_msgs/msg/BoundingBox3D": "geometry_msgs/Pose center\ngeometry_msgs/Vector3 size\n",
    "vision_msgs/msg/Detection3D": (
        "std_msgs/Header header\nvision_msgs/ObjectHypothesisWithPose[] results\n"
        "vision_msgs/BoundingBox3D bbox\nstring id\n"),
    "vision_msgs/msg/Detection3DArray": "std_msgs/Header header\nvision_msgs/Detection3D[] detections\n",
}


class BagError(ValueError):
    """The recording cannot be read as asked: not a bag, no such topic, not a PointCloud2 topic."""


@dataclass(frozen=True)
class CloudMessage:
    """One message of the topic: ``index`` counts from 0 in log-time order; ``log_time_ns`` is the bag's
    timestamp; ``message`` is the deserialised PointCloud2, or None where ``error`` says why it could not be."""

    index: int
    log_time_ns: int
    message: Any | None
    error: str | None = None

    @property
    def stamp_ns(self) -> int:
        stamp = self.message.header.stamp
        return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)

    @property
    def frame_id(self) -> str:
        return str(self.message.header.frame_id)


def is_bag(path: str | Path) -> bool:
    """A ROS 1 ``.bag`` file or a ROS 2 bag folder (``metadata.yaml`` inside)."""
    path = Path(path)
    return (path.is_file() and path.suffix == ".bag") or (path.is_dir() and (path / "metadata.yaml").is_file())


def bag_kind(path: str | Path) -> tuple[str, str | None]:
    """``("ros1", None)`` or ``("ros2", storage)`` with storage ``sqlite3`` or ``mcap``."""
    path = Path(path)
    if path.suffix == ".bag":
        return "ros1", None
    import yaml

    info = yaml.safe_load((path / "metadata.yaml").read_text()).get("rosbag2_bagfile_information", {})
    return "ros2", str(info.get("storage_identifier", "sqlite3"))


def _rosbags():
    try:
        import rosbags  # noqa: F401
    except ImportError as error:
        raise ImportError(f"ROS bags need rosbags: pip install 'tadp[ros]' ({error})") from None


def read_cloud_messages(path: str | Path, topic: str) -> Iterator[CloudMessage]:
    """Every message on ``topic``, deserialised; one that cannot be is yielded with its ``error``."""
    _rosbags()
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    if not is_bag(path):
        raise BagError(f"{path} is neither a ROS 1 .bag file nor a ROS 2 bag folder (with metadata.yaml)")
    try:
        reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except AnyReaderError as error:
        raise BagError(f"cannot open {path}: {error}") from None
    try:
        connections = [c for c in reader.connections if c.topic == topic]
        if not connections:
            topics = sorted({f"{c.topic} ({c.msgtype})" for c in reader.connections})
            raise BagError(f"{path} has no topic {topic}; it has {', '.join(topics) or 'none'}")
        wrong = sorted({c.msgtype for c in connections if c.msgtype != POINTCLOUD2})
        if wrong:
            raise BagError(f"topic {topic} carries {', '.join(wrong)}, not {POINTCLOUD2}")
        for index, (connection, timestamp, raw) in enumerate(reader.messages(connections=connections)):
            try:
                yield CloudMessage(index, int(timestamp), reader.deserialize(raw, connection.msgtype))
            except Exception as error:  # rosbags' own deserialisation errors, whatever the bytes
                yield CloudMessage(index, int(timestamp), None, f"{type(error).__name__}: {error}")
    finally:
        reader.close()


def build_message(typestore, typename: str, **values):
    """A message of ``typename`` with every field at its zero value (recursively), then ``values`` set."""
    from rosbags.typesys.store import Nodetype

    def zero(desc):
        kind, spec = desc
        if kind == Nodetype.BASE:
            name = spec[0]
            return "" if name == "string" else False if name == "bool" else \
                0.0 if name.startswith("float") else 0
        if kind == Nodetype.NAME:
            return build_message(typestore, spec)
        sub, length = spec
        if kind == Nodetype.ARRAY:
            if sub[0] == Nodetype.BASE and sub[1][0] != "string":
                return np.zeros(length, dtype=_NUMPY_OF.get(sub[1][0], np.float64))
            return [zero(sub) for _ in range(length)]
        if sub[0] == Nodetype.BASE and sub[1][0] != "string":  # a numeric sequence: rosbags wants an ndarray
            return np.zeros(0, dtype=_NUMPY_OF.get(sub[1][0], np.float64))
        return []

    _, fields = typestore.fielddefs[typename]
    kwargs = {name: values[name] if name in values else zero(desc) for name, desc in fields}
    unknown = set(values) - {name for name, _ in fields}
    if unknown:
        raise TypeError(f"{typename} has no field {', '.join(sorted(unknown))}")
    return typestore.types[typename](**kwargs)


_NUMPY_OF = {"bool": np.bool_, "int8": np.int8, "uint8": np.uint8, "byte": np.uint8, "char": np.uint8,
             "int16": np.int16, "uint16": np.uint16, "int32": np.int32, "uint32": np.uint32, "int64": np.int64,
             "uint64": np.uint64, "float32": np.float32, "float64": np.float64}

def _yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    return 0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0)


class BagWriter:
    """The output recording: :data:`MARKERS_TOPIC` and :data:`DETECTIONS_TOPIC`, one message each per input
    message, of the kind the input was (``kind``: ``ros1``, or ``ros2`` with ``storage`` sqlite3 or mcap)."""

    def __init__(self, path: str | Path, kind: str, storage: str | None = None):
        _rosbags()
        from rosbags.typesys import Stores, get_typestore, get_types_from_msg

        self.path, self.kind = Path(path), kind
        self.typestore = get_typestore(Stores.ROS1_NOETIC if kind == "ros1" else Stores.ROS2_HUMBLE)
        types = {}
        for name, text in VISION_MSGS.items():
            types.update(get_types_from_msg(text, name))
        self.typestore.register(types)
        if kind == "ros1":
            from rosbags.rosbag1 import Writer

            self.writer = Writer(self.path)
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer

            plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
            self.writer = Writer(self.path, version=9, storage_plugin=plugin)
        self.writer.open()
        self.markers = self.writer.add_connection(MARKERS_TOPIC, "visualization_msgs/msg/MarkerArray",
                                                  typestore=self.typestore)
        self.detections = self.writer.add_connection(DETECTIONS_TOPIC, "vision_msgs/msg/Detection3DArray",
                                                     typestore=self.typestore)
        self.counts = {MARKERS_TOPIC: 0, DETECTIONS_TOPIC: 0}

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.writer.close()

    def _serialize(self, message, typename: str):
        if self.kind == "ros1":
            return self.typestore.serialize_ros1(message, typename)
        return self.typestore.serialize_cdr(message, typename)

    def _header(self, stamp_ns: int, frame_id: str):
        stamp = build_message(self.typestore, "builtin_interfaces/msg/Time", sec=stamp_ns // 1_000_000_000,
                              nanosec=stamp_ns % 1_000_000_000)
        return build_message(self.typestore, "std_msgs/msg/Header", stamp=stamp, frame_id=frame_id)

    def _pose(self, box: dict):
        ts = self.typestore
        x, y, z, w = _yaw_quaternion(float(box["yaw"]))
        return build_message(ts, "geometry_msgs/msg/Pose",
                             position=build_message(ts, "geometry_msgs/msg/Point", x=float(box["x"]),
                                                    y=float(box["y"]), z=float(box["z"])),
                             orientation=build_message(ts, "geometry_msgs/msg/Quaternion", x=x, y=y, z=z, w=w))

    def _size(self, box: dict):
        return build_message(self.typestore, "geometry_msgs/msg/Vector3", x=float(box["l"]), y=float(box["w"]),
                             z=float(box["h"]))

    def write(self, log_time_ns: int, stamp_ns: int, frame_id: str, boxes: list[dict]) -> None:
        """One frame's ``boxes`` (the JSON box schema: x, y, z, l, w, h, yaw, score, label, class_index) on
        both topics."""
        ts = self.typestore
        header = self._header(stamp_ns, frame_id)
        markers = [build_message(ts, "visualization_msgs/msg/Marker", header=header, ns="tadp", id=0, action=3)]
        detections = []
        for k, box in enumerate(boxes):
            class_colour = CLASS_COLOURS[min(int(box.get("class_index", 0)), len(CLASS_COLOURS) - 1)]
            r, g, b = (v / 255 for v in class_colour)
            colour = build_message(ts, "std_msgs/msg/ColorRGBA", r=r, g=g, b=b, a=0.45)
            markers.append(build_message(ts, "visualization_msgs/msg/Marker", header=header, ns="tadp/boxes",
                                         id=k, type=1, action=0, pose=self._pose(box), scale=self._size(box),
                                         color=colour))
            above = dict(box, z=float(box["z"]) + float(box["h"]) / 2 + 0.4, yaw=0.0)
            markers.append(build_message(
                ts, "visualization_msgs/msg/Marker", header=header, ns="tadp/labels", id=k, type=9, action=0,
                pose=self._pose(above), scale=build_message(ts, "geometry_msgs/msg/Vector3", z=0.6),
                color=build_message(ts, "std_msgs/msg/ColorRGBA", r=1.0, g=1.0, b=1.0, a=1.0),
                text=f"{box['label']} {float(box['score']):.2f}"))
            hypothesis = build_message(ts, "vision_msgs/msg/ObjectHypothesis", class_id=str(box["label"]),
                                       score=float(box["score"]))
            with_pose = build_message(ts, "vision_msgs/msg/ObjectHypothesisWithPose", hypothesis=hypothesis,
                                      pose=build_message(ts, "geometry_msgs/msg/PoseWithCovariance",
                                                         pose=self._pose(box)))
            bbox = build_message(ts, "vision_msgs/msg/BoundingBox3D", center=self._pose(box), size=self._size(box))
            detections.append(build_message(ts, "vision_msgs/msg/Detection3D", header=header, results=[with_pose],
                                            bbox=bbox, id=str(k)))
        array = build_message(ts, "visualization_msgs/msg/MarkerArray", markers=markers)
        self.writer.write(self.markers, log_time_ns, self._serialize(array, "visualization_msgs/msg/MarkerArray"))
        detection_array = build_message(ts, "vision_msgs/msg/Detection3DArray", header=header,
                                        detections=detections)
        self.writer.write(self.detections, log_time_ns,
                          self._serialize(detection_array, "vision_msgs/msg/Detection3DArray"))
        self.counts[MARKERS_TOPIC] += 1
        self.counts[DETECTIONS_TOPIC] += 1
