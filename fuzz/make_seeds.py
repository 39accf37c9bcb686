"""Writes the seed inputs of the fuzz targets into fuzz/seeds/<target>/ (small, committed), from
files the formats' own writers make: mcap-ros2-support, mcap, mcap-protobuf-support, zarr-python,
pyarrow (LeRobot metadata, and a ptpdata store). Run by scripts/fuzz.sh --seeds
with the project venv: `.venv/bin/python fuzz/make_seeds.py PTPDATA_BINARY`."""
import json
import os
import pathlib
import subprocess
import sys
import tempfile

HERE = pathlib.Path(__file__).resolve().parent
REPO = HERE.parent
SEP = b"\n#####\n"
sys.path.insert(0, str(REPO / "tests/e2e/py"))


def put(target, name, data):
    d = HERE / "seeds" / target
    d.mkdir(parents=True, exist_ok=True)
    (d / name).write_bytes(data)


def main(ptpdata):
    tmp = pathlib.Path(tempfile.mkdtemp())
    py = sys.executable
    # MCAP files: ROS 2 CDR (zstd chunks), JSON, protobuf
    subprocess.run([py, REPO / "tests/e2e/py/make_mcap.py", tmp / "ros2.mcap"], check=True)
    subprocess.run([py, REPO / "tests/e2e/py/make_mcap.py", tmp / "json.mcap", "json"], check=True)
    subprocess.run([py, REPO / "tests/e2e/py/mcap_robot.py", "make", tmp / "pb.mcap", "protobuf"],
                   check=True)
    for n in ["ros2", "json"]:
        put("mcap", f"{n}.mcap", (tmp / f"{n}.mcap").read_bytes())
    from mcap.reader import make_reader
    # CDR messages of each schema (first byte picks the schema in the target)
    pick = {"sensor_msgs/msg/JointState": 0, "std_msgs/msg/Float64MultiArray": 1}
    seen = set()
    with open(tmp / "ros2.mcap", "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if schema.name in pick and schema.name not in seen:
                seen.add(schema.name)
                put("ros2_cdr", schema.name.replace("/", "_"), bytes([pick[schema.name]]) + message.data)
    # protobuf: descriptor set + name + one message per schema
    seen = set()
    with open(tmp / "pb.mcap", "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if schema.name in seen or len(schema.data) > 60000:
                continue
            seen.add(schema.name)
            name = schema.name.encode()
            data = len(schema.data).to_bytes(2, "little") + schema.data + bytes([len(name)]) + name \
                + message.data
            put("protobuf", schema.name.replace(".", "_"), data)
    # mapping files
    put("mcap_mapping", "docs.toml", b"\x00" + b"""fps = 10
time = "log"
max_age = 0.25

[episodes]
split = "gap"
gap = 1.0

[[features]]
name = "observation.state"
topic = "/joint_states"
field = "position"

[[features]]
name = "action"
topic = "/cmd"
fields = ["data", "layout.data_offset"]
kind = "action"
time = "header"
""")
    put("mcap_mapping", "docs.json", b"\x01" + json.dumps({
        "fps": 20, "time": "header",
        "episodes": {"split": "topic", "topic": "/episode"},
        "features": [{"name": "observation.images.top", "topic": "/cam", "kind": "image"},
                     {"name": "action", "topic": "/cmd", "field": "data", "dtype": "float32"}],
    }).encode())
    # LeRobot v2.1 metadata, from the test suite's own writer (2 episodes, one 8x8 PNG camera)
    lr = tmp / "lerobot"
    subprocess.run([py, REPO / "tests/e2e/py/make_lerobot.py", lr, "v21", "png", "2", "8x8", "1"],
                   check=True, stdout=subprocess.DEVNULL)
    meta = lr / "meta"
    put("lerobot_meta", "v21-png", SEP.join([
        (meta / "info.json").read_bytes(), (meta / "episodes.jsonl").read_bytes(),
        (meta / "tasks.jsonl").read_bytes(), b""]))
    # zarr v2 arrays (zarr-python): action (20, 2) float32 in one Blosc chunk, episode_ends
    import numpy as np
    import zarr
    for comp in ["blosc", "zstd", "none"]:
        root = zarr.open_group(str(tmp / f"{comp}.zarr"), mode="w")
        kw = {} if comp == "blosc" else {"compressor": None} if comp == "none" else {
            "compressor": __import__("numcodecs").Zstd(level=3)}
        root.create_dataset("data/action", data=np.arange(40, dtype=np.float32).reshape(20, 2),
                            chunks=(20, 2), **kw)
        root.create_dataset("meta/episode_ends", data=np.array([8, 20], dtype=np.int64), chunks=(2,), **kw)
        z = tmp / f"{comp}.zarr"
        put("zarr", comp, SEP.join([
            (z / "data/action/.zarray").read_bytes(), (z / "data/action/0.0").read_bytes(),
            (z / "meta/episode_ends/.zarray").read_bytes(), (z / "meta/episode_ends/0").read_bytes()]))
    # a small store written by ptpdata (the zstd zarr buffer above: 2 episodes, 20 frames)
    store = tmp / "store"
    subprocess.run([ptpdata, "ingest", tmp / "zstd.zarr", "--out", store, "-q"], check=True)
    put("store", "zarr-2x10", SEP.join([(store / n).read_bytes() for n in
                                   ["manifest.json", "stats.json", "episodes.parquet",
                                    "frames/part-00000.parquet"]]))


if __name__ == "__main__":
    main(sys.argv[1])
