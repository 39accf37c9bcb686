"""Writes ROS 2 MCAP recordings with the reference Python writer (mcap-ros2-support), with values
the Rust decoder is checked against: `make_mcap.py OUT.mcap`.

Topics: /joint_states (sensor_msgs/msg/JointState, 50 msgs at 50 Hz), /cmd
(std_msgs/msg/Float64MultiArray, 25 msgs), /pose (geometry_msgs/msg/PoseStamped, 10 msgs);
`make_mcap.py OUT.mcap json` writes /gripper as JSON (jsonschema) messages instead, 20 msgs.
"""
import json
import sys

from mcap_ros2.writer import Writer

from ros2_schemas import JOINT_STATE, MULTI_ARRAY, POSE_STAMPED




if len(sys.argv) > 2 and sys.argv[2] == "json":
    from mcap.writer import Writer as PlainWriter
    with open(sys.argv[1], "wb") as f:
        w = PlainWriter(f)
        w.start()
        schema = w.register_schema(
            name="Gripper", encoding="jsonschema",
            data=json.dumps({"type": "object", "properties": {"width": {"type": "number"}}}).encode())
        ch = w.register_channel(topic="/gripper", message_encoding="json", schema_id=schema)
        for i in range(20):
            w.add_message(channel_id=ch, log_time=i * 1000, publish_time=i * 1000, sequence=i,
                          data=json.dumps({"width": i * 0.25, "closed": i % 2 == 0, "id": i}).encode())
        w.finish()
    sys.exit(0)

with open(sys.argv[1], "wb") as f:
    w = Writer(f)
    js = w.register_msgdef("sensor_msgs/msg/JointState", JOINT_STATE)
    ma = w.register_msgdef("std_msgs/msg/Float64MultiArray", MULTI_ARRAY)
    ps = w.register_msgdef("geometry_msgs/msg/PoseStamped", POSE_STAMPED)
    for i in range(50):
        t = 1_000_000_000 + i * 20_000_000
        w.write_message("/joint_states", js, {
            "header": {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}, "frame_id": "base"},
            "name": ["j0", "j1", "j2"],
            "position": [i * 0.1, -i * 0.2, 0.5],
            "velocity": [1.0, 2.0, 3.0],
            "effort": [],
        }, log_time=t, publish_time=t, sequence=i)
        if i % 2 == 0:
            w.write_message("/cmd", ma, {
                "layout": {"dim": [{"label": "x", "size": 2, "stride": 2}], "data_offset": 0},
                "data": [float(i), float(i) + 0.5],
            }, log_time=t + 1000, publish_time=t + 1000, sequence=i)
        if i % 5 == 0:
            w.write_message("/pose", ps, {
                "header": {"stamp": {"sec": 1, "nanosec": i}, "frame_id": "world"},
                "pose": {"position": {"x": i, "y": 2.0, "z": 3.0},
                         "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
            }, log_time=t + 2000, publish_time=t + 2000, sequence=i)
    w.finish()
