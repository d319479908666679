"""ROS bags through ``tadp detect-batch``: bags written with rosbags from the real KITTI frames in several
PointCloud2 layouts (ROS 2 sqlite3 and MCAP, ROS 1), a bad message among them, the output bag read back, and
every frame's boxes held equal to ``tadp detect`` on the same cloud."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags", reason="ROS bags need rosbags: pip install 'tadp[ros]' (make setup installs it)")

from rosbags.highlevel import AnyReader  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from tadp.cli import main  # noqa: E402
from tadp.core.cloud_formats.pointcloud2 import encode_pointcloud2  # noqa: E402
from tadp.runtime.bags import DETECTIONS_TOPIC, MARKERS_TOPIC, build_message  # noqa: E402

FRAMES = ("000008", "000001", "000003")

# name -> (columns, ROS datatypes, point_step or None, row padding, big endian): what drivers publish.
LAYOUTS = {
    # Float32 x, y, z, intensity: the KITTI-to-ROS converters' layout, intensity 0-1.
    "float32_xyzi": (("x", "y", "z", "intensity"), {"x": 7, "y": 7, "z": 7, "intensity": 7}, None, 0, False),
    # Velodyne's driver: padded to 32 bytes, float intensity 0-255, a ring and a time field.
    "velodyne_padded": (("x", "y", "z", "intensity", "ring", "time"),
                        {"x": 7, "y": 7, "z": 7, "intensity": 7, "ring": 4, "time": 7}, 32, 0, False),
    # An Ouster-like layout: float64 coordinates, uint16 reflectivity-as-intensity, rows padded, big endian.
    "float64_uint16_bigendian": (("x", "y", "z", "intensity"), {"x": 8, "y": 8, "z": 8, "intensity": 4}, None, 6,
                                 True),
}


def _columns(points: np.ndarray, layout: str) -> tuple[dict, np.ndarray]:
    """The fields written for ``points`` in ``layout``, and the cloud the model should see from them."""
    names, datatypes, _, _, _ = LAYOUTS[layout]
    intensity = {"float32_xyzi": points[:, 3], "velodyne_padded": np.round(points[:, 3] * 255),
                 "float64_uint16_bigendian": np.round(points[:, 3] * 65535)}[layout]
    columns = {"x": points[:, 0], "y": points[:, 1], "z": points[:, 2], "intensity": intensity,
               "ring": np.arange(len(points)) % 64, "time": np.linspace(0, 0.1, len(points))}
    divisor = {"float32_xyzi": 1.0, "velodyne_padded": 255.0, "float64_uint16_bigendian": 65535.0}[layout]
    seen = points[:, :4].astype(np.float32).copy()
    seen[:, 3] = (intensity.astype(np.float64) * (1.0 / divisor)).astype(np.float32)
    return {n: columns[n] for n in names}, seen


def _write_bag(path: Path, kind: str, storage: str | None, clouds: list[tuple[dict, str]], broken_at: int | None):
    """A bag with one PointCloud2 per cloud on /points (log time = stamp = 100 ms apart); the message at
    ``broken_at`` declares a field outside its points."""
    typestore = get_typestore(Stores.ROS1_NOETIC if kind == "ros1" else Stores.ROS2_HUMBLE)
    if kind == "ros1":
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP if storage == "mcap"
                        else StoragePlugin.SQLITE3)
    serialize = typestore.serialize_ros1 if kind == "ros1" else typestore.serialize_cdr
    with writer:
        connection = writer.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=typestore)
        for index, (columns, layout_name) in enumerate(clouds):
            _, datatypes, step, padding, big_endian = LAYOUTS[layout_name]
            count = len(columns["x"])
            height = 2 if padding else 1
            layout, data = encode_pointcloud2(columns, datatypes, point_step=step, width=count // height,
                                              height=height, row_padding=padding, big_endian=big_endian)
            fields = [build_message(typestore, "sensor_msgs/msg/PointField", name=f.name,
                                    offset=f.offset + (400 if index == broken_at and f.name == "z" else 0),
                                    datatype=f.datatype, count=1) for f in layout.fields]
            stamp_ns = 1_700_000_000_000_000_000 + index * 100_000_000
            header = build_message(typestore, "std_msgs/msg/Header", frame_id="velodyne", stamp=build_message(
                typestore, "builtin_interfaces/msg/Time", sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9))
            message = build_message(typestore, "sensor_msgs/msg/PointCloud2", header=header, height=layout.height,
                                    width=layout.width, fields=fields, is_bigendian=big_endian,
                                    point_step=layout.point_step, row_step=layout.row_step,
                                    data=np.frombuffer(data, dtype=np.uint8), is_dense=True)
            writer.write(connection, stamp_ns, serialize(message, "sensor_msgs/msg/PointCloud2"))


def _read_output(path: Path) -> dict[str, list]:
    out: dict[str, list] = {}
    with AnyReader([path]) as reader:
        for connection, timestamp, raw in reader.messages():
            out.setdefault(connection.topic, []).append((timestamp, reader.deserialize(raw, connection.msgtype)))
    return out


@pytest.fixture(scope="module")
def expected(shipped_onnx, kitti_dir, tmp_path_factory):
    """``tadp detect`` on each cloud the bags carry, as the model sees it: ``{(frame, layout): boxes}``."""
    from tadp.core.kitti import read_points

    folder = tmp_path_factory.mktemp("clouds")
    clouds, files = {}, []
    for frame in FRAMES:
        points = read_points(kitti_dir / "velodyne" / f"{frame}.bin")
        points = points[: len(points) // 2 * 2]  # even, so the padded layout fills two rows
        for layout in LAYOUTS:
            columns, seen = _columns(points, layout)
            clouds[frame, layout] = columns
            np.save(folder / f"{frame}_{layout}.npy", seen)
            files.append(str(folder / f"{frame}_{layout}.npy"))
    report = folder / "detect.json"
    main(["detect", *files, "--onnx", str(shipped_onnx[0]), "--threads", "1", "--json", str(report)])
    boxes = {tuple(Path(r["file"]).stem.split("_", 1)): r["boxes"] for r in json.loads(report.read_text())["results"]}
    return clouds, boxes


@pytest.mark.parametrize("kind,storage", [("ros2", "sqlite3"), ("ros2", "mcap"), ("ros1", None)])
def test_bag_through_detect_batch_equals_detect(kind, storage, expected, shipped_onnx, tmp_path, capsys):
    clouds, boxes = expected
    order = [(frame, layout) for layout in LAYOUTS for frame in FRAMES]  # every layout in every bag
    broken_at = 4
    bag = tmp_path / ("drive.bag" if kind == "ros1" else "drive")
    _write_bag(bag, kind, storage, [(clouds[key], key[1]) for key in order], broken_at)
    out = tmp_path / "out"
    command = ["detect-batch", str(bag), "--topic", "/points", "--onnx", str(shipped_onnx[0]), "--threads", "1",
               "--out", str(out)]
    assert main(command) == 1  # one message failed; the others went on
    summary = json.loads(capsys.readouterr().out)
    assert (summary["files"], summary["done"], summary["failed"]) == (len(order), len(order) - 1, 1)
    errors = [json.loads(line) for line in (out / "errors.jsonl").read_text().splitlines()]
    assert [(e["message_index"], e["log_time_ns"]) for e in errors] == [
        (broken_at, 1_700_000_000_000_000_000 + broken_at * 100_000_000)]
    assert "outside the point_step" in errors[0]["message"]

    output = out / ("detections.bag" if kind == "ros1" else "detections")
    if kind == "ros2":
        metadata = (output / "metadata.yaml").read_text()
        assert f"storage_identifier: {storage}" in metadata
    topics = _read_output(output)
    assert {t: len(m) for t, m in topics.items()} == {MARKERS_TOPIC: len(order) - 1, DETECTIONS_TOPIC: len(order) - 1}
    done = [k for i, k in enumerate(order) if i != broken_at]
    assert sum(len(boxes[k]) for k in done) >= len(done)  # real cars on the frames, not empty arrays compared
    for (frame, layout), (log_time, detections), (_, markers) in zip(done, topics[DETECTIONS_TOPIC],
                                                                     topics[MARKERS_TOPIC]):
        index = order.index((frame, layout))
        stamp_ns = 1_700_000_000_000_000_000 + index * 100_000_000
        assert log_time == stamp_ns
        assert detections.header.frame_id == "velodyne"
        assert detections.header.stamp.sec * 10**9 + detections.header.stamp.nanosec == stamp_ns
        want = boxes[frame, layout]
        assert len(detections.detections) == len(want), (frame, layout)
        for got, box in zip(detections.detections, want):
            centre = got.bbox.center.position
            assert (centre.x, centre.y, centre.z) == pytest.approx((box["x"], box["y"], box["z"]), abs=1e-6)
            assert (got.bbox.size.x, got.bbox.size.y, got.bbox.size.z) == pytest.approx(
                (box["l"], box["w"], box["h"]), abs=1e-6)
            q = got.bbox.center.orientation
            turn = 2 * np.arctan2(q.z, q.w) - box["yaw"]  # the same heading, up to whole turns
            assert (turn + np.pi) % (2 * np.pi) - np.pi == pytest.approx(0, abs=1e-6)
            assert got.results[0].hypothesis.class_id == box["label"]
            assert got.results[0].hypothesis.score == pytest.approx(box["score"], abs=1e-7)
        # The marker array clears the last frame's markers, then a cube and a label per box.
        assert markers.markers[0].action == 3
        cubes = [m for m in markers.markers if m.type == 1]
        texts = [m for m in markers.markers if m.type == 9]
        assert len(cubes) == len(texts) == len(want)
        assert all(m.header.frame_id == "velodyne" for m in markers.markers)
        # The JSON record of the message is the same detection.
        record = json.loads((out / "json" / f"{index:06d}.json").read_text())
        assert record["boxes"] == want and record["frame_id"] == "velodyne"

    # A rerun detects nothing again and rebuilds the same output bag.
    assert main(command) == 1
    again = json.loads(capsys.readouterr().out)
    assert (again["done"], again["skipped"], again["failed"]) == (0, len(order) - 1, 1)
    assert {t: len(m) for t, m in _read_output(output).items()} == {MARKERS_TOPIC: len(order) - 1,
                                                                    DETECTIONS_TOPIC: len(order) - 1}


def test_a_bag_without_the_topic_says_what_it_has(expected, shipped_onnx, tmp_path):
    clouds, _ = expected
    bag = tmp_path / "drive"
    _write_bag(bag, "ros2", "sqlite3", [(clouds[FRAMES[0], "float32_xyzi"], "float32_xyzi")], None)
    with pytest.raises(SystemExit, match=r"no topic /lidar; it has /points \(sensor_msgs/msg/PointCloud2\)"):
        main(["detect-batch", str(bag), "--topic", "/lidar", "--onnx", str(shipped_onnx[0]), "--out",
              str(tmp_path / "out")])
    assert not (tmp_path / "out").exists()
    with pytest.raises(SystemExit, match="name its PointCloud2 topic with --topic"):
        main(["detect-batch", str(bag), "--onnx", str(shipped_onnx[0]), "--out", str(tmp_path / "out")])
