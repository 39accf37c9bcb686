"""A robot recording in MCAP, written with the reference Python writers, and an independent
as-of alignment oracle for the store ptpdata makes from it.

  mcap_robot.py make OUT.mcap VARIANT     VARIANT: ros2 | ros2_nan (one joint reading NaN) | json | protobuf
  mcap_robot.py check OUT.mcap MAPPING.json STORE

The recording: joint positions at ~50 Hz with jittered log times, commands at 20 Hz that stall
for 0.6 s in the first episode (so ticks go stale), cameras at 10 Hz (PNG and JPEG
CompressedImage; ros2 also a raw bgr8 Image), an /episode marker at the start of each episode,
and two episodes 2 s apart. `check` re-reads the file with the mcap package's decoders, lays the
ticks, takes the latest message at or before each tick within max_age, drops stale ticks, and
compares every frame of the store (images decoded with Pillow; JPEG within a small tolerance
because decoders differ in their IDCT) and the sync report in the manifest. Prints OK or raises.
"""
import bisect
import glob
import io
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from ros2_schemas import COMPRESSED, IMAGE, JOINT_STATE, MULTI_ARRAY, STRING  # noqa: E402

H, W = 24, 32
EPISODES = [(0.0, 3.0), (5.0, 7.5)]


def img(k, cam):
    y, x = np.mgrid[0:H, 0:W]
    out = np.empty((H, W, 3), np.uint8)
    for c in range(3):
        out[..., c] = (128 + 100 * np.sin(x / (4 + c) + k / 3 + cam) * np.cos(y / 5 - c)).astype(np.uint8)
    return out


def encode(a, fmt):
    from PIL import Image
    b = io.BytesIO()
    Image.fromarray(a).save(b, format=fmt, **({"quality": 95} if fmt == "JPEG" else {}))
    return b.getvalue()


def timeline():
    """(topic, log_time_ns, payload dict) in log-time order."""
    rng = np.random.default_rng(3)
    ev = []
    for ei, (a, b) in enumerate(EPISODES):
        ev.append(("/episode", int(a * 1e9), {"data": f"episode {ei}"}))
        t, k = a, 0
        while t <= b:
            ev.append(("/joint_states", int(t * 1e9) + int(rng.integers(0, 3_000_000)),
                       {"position": [float(np.sin(t + j)) for j in range(4)], "k": k}))
            t += 0.02
            k += 1
        t = a
        while t <= b:
            if not (ei == 0 and 1.2 <= t - a < 1.8):
                ev.append(("/cmd", int(t * 1e9) + 1_000_000, {"data": [t, 2 * t, -t]}))
            t += 0.05
        t, k = a, 0
        while t <= b:
            ev.append(("/camera/png", int(t * 1e9) + 5_000_000, {"k": k + 100 * ei, "cam": 0}))
            ev.append(("/camera/jpeg", int(t * 1e9) + 6_000_000, {"k": k + 100 * ei, "cam": 1}))
            ev.append(("/camera/raw", int(t * 1e9) + 7_000_000, {"k": k + 100 * ei, "cam": 2}))
            t += 0.1
            k += 1
    ev.sort(key=lambda e: e[1])
    return ev




def header(t):
    return {"stamp": {"sec": t // 1_000_000_000, "nanosec": t % 1_000_000_000}, "frame_id": "base"}


def make_ros2(out, nan=False):
    from mcap_ros2.writer import Writer
    with open(out, "wb") as f:
        w = Writer(f)
        s = {"/joint_states": w.register_msgdef("sensor_msgs/msg/JointState", JOINT_STATE),
             "/cmd": w.register_msgdef("std_msgs/msg/Float64MultiArray", MULTI_ARRAY),
             "/camera/png": w.register_msgdef("sensor_msgs/msg/CompressedImage", COMPRESSED),
             "/episode": w.register_msgdef("std_msgs/msg/String", STRING),
             "/camera/raw": w.register_msgdef("sensor_msgs/msg/Image", IMAGE)}
        s["/camera/jpeg"] = s["/camera/png"]
        for topic, t, p in timeline():
            if topic == "/joint_states":
                if nan and 40 <= p["k"] < 60:
                    p["position"][2] = float("nan")  # ros2_nan: one joint reading is NaN
                m = {"header": header(t - 3_000_000), "name": ["a", "b", "c", "d"], "position": p["position"],
                     "velocity": [], "effort": []}
            elif topic == "/cmd":
                m = {"layout": {"dim": [], "data_offset": 0}, "data": p["data"]}
            elif topic == "/episode":
                m = p
            elif topic == "/camera/raw":
                a = img(p["k"], p["cam"])[..., ::-1]
                m = {"header": header(t), "height": H, "width": W, "encoding": "bgr8", "is_bigendian": 0,
                     "step": W * 3, "data": a.tobytes()}
            else:
                fmt = "PNG" if topic == "/camera/png" else "JPEG"
                m = {"header": header(t), "format": fmt.lower(), "data": encode(img(p["k"], p["cam"]), fmt)}
            w.write_message(topic=topic, schema=s[topic], message=m, log_time=t, publish_time=t)
        w.finish()


def make_json(out):
    import base64
    from mcap.writer import Writer
    with open(out, "wb") as f:
        w = Writer(f)
        w.start()
        chans = {}
        for topic in ["/joint_states", "/cmd", "/camera/png", "/camera/jpeg", "/episode"]:
            sid = w.register_schema(name=topic.strip("/").replace("/", "."), encoding="jsonschema",
                                    data=json.dumps({"type": "object"}).encode())
            chans[topic] = w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        for seq, (topic, t, p) in enumerate(timeline()):
            if topic == "/camera/raw":
                continue
            if topic.startswith("/camera"):
                fmt = "PNG" if topic == "/camera/png" else "JPEG"
                # foxglove.CompressedImage in JSON: bytes are base64
                m = {"timestamp": {"sec": t // 10**9, "nsec": t % 10**9}, "frame_id": "cam", "format": fmt.lower(),
                     "data": base64.b64encode(encode(img(p["k"], p["cam"]), fmt)).decode()}
            elif topic == "/joint_states":
                m = {"position": p["position"], "names": ["a", "b", "c", "d"]}
            else:
                m = p
            w.add_message(channel_id=chans[topic], log_time=t, publish_time=t, sequence=seq, data=json.dumps(m).encode())
        w.finish()


def make_protobuf(out):
    from mcap_protobuf.writer import Writer
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
    from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
    from foxglove_schemas_protobuf.Log_pb2 import Log
    with open(out, "wb") as f:
        w = Writer(f)
        for topic, t, p in timeline():
            if topic == "/camera/raw":
                continue
            if topic.startswith("/camera"):
                fmt = "PNG" if topic == "/camera/png" else "JPEG"
                m = CompressedImage(frame_id="cam", format=fmt.lower(), data=encode(img(p["k"], p["cam"]), fmt))
                m.timestamp.FromNanoseconds(t)
            elif topic == "/joint_states":
                m = PoseInFrame(frame_id="base")
                m.timestamp.FromNanoseconds(t)
                x = p["position"]
                m.pose.position.x, m.pose.position.y, m.pose.position.z = x[0], x[1], x[2]
                m.pose.orientation.w = x[3]
            elif topic == "/cmd":
                m = Vector3(x=p["data"][0], y=p["data"][1], z=p["data"][2])
            else:
                m = Log(message=p["data"])
            w.write_message(topic=topic, message=m, log_time=t, publish_time=t)
        w.finish()


def read(path):
    """topic -> [(log_time, decoded)] with the mcap package's decoders."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory as Ros2
    from mcap_protobuf.decoder import DecoderFactory as Proto
    out, decoders = {}, {}
    factories = [Ros2(), Proto()]
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if channel.message_encoding == "json":
                v = json.loads(message.data)
            else:
                if channel.id not in decoders:
                    decoders[channel.id] = next(d for d in (fac.decoder_for(channel.message_encoding, schema)
                                                            for fac in factories) if d is not None)
                v = decoders[channel.id](message.data)
            out.setdefault(channel.topic, []).append((message.log_time, v))
    return out


def get(v, path):
    for p in path.split("."):
        v = v[p] if isinstance(v, dict) else getattr(v, p)
    return v


def numbers(v, fm):
    paths = [fm["field"]] if fm.get("field") else fm.get("fields")
    out = []
    for p in paths:
        x = get(v, p)
        out.extend(list(x) if hasattr(x, "__len__") else [x])
    return [float(a) for a in out]


def image(v):
    from PIL import Image
    import base64
    d = get(v, "data")
    if isinstance(d, str):
        d = base64.b64decode(d)
    if hasattr(v, "encoding") or (isinstance(v, dict) and "encoding" in v):
        a = np.frombuffer(bytes(d), np.uint8).reshape(H, W, 3)
        return a[..., ::-1], False
    fmt = get(v, "format")
    return np.asarray(Image.open(io.BytesIO(bytes(d))).convert("RGB")), fmt == "jpeg"


def check(path, mapping_path, store):
    import pyarrow as pa
    import pyarrow.parquet as pq
    mp = json.load(open(mapping_path))
    msgs = read(path)
    fps, max_age = mp["fps"], mp.get("max_age", 2.0 / mp["fps"])
    step = 1e9 / fps
    feats = mp["features"]
    def stamp(v):
        has_header = ("header" in v) if isinstance(v, dict) else hasattr(v, "header")
        ts = get(v, "header.stamp") if has_header else get(v, "timestamp")
        if isinstance(ts, dict):
            return ts["sec"] * 10**9 + ts.get("nanosec", ts.get("nsec", 0))
        if hasattr(ts, "seconds"):
            return ts.seconds * 10**9 + ts.nanos
        return ts.sec * 10**9 + ts.nanosec

    def clock(f, t, v):
        return stamp(v) if f.get("time", mp.get("time", "log")) == "header" else t
    # (re-sorted by the chosen clock, as an as-of join on that clock needs)
    per = [sorted(((clock(f, t, v), v) for t, v in msgs[f["topic"]]), key=lambda x: x[0]) for f in feats]
    times = [[t for t, _ in p] for p in per]
    allt = sorted(t for ts in times for t in ts)
    split = mp.get("episodes", {"split": "file"})
    if split["split"] == "gap":
        segs, start = [], allt[0]
        for a, b in zip(allt, allt[1:]):
            if b - a > split["gap"] * 1e9:
                segs.append((start, a))
                start = b
        segs.append((start, allt[-1]))
    elif split["split"] == "topic":
        marks = sorted(t for t, _ in msgs[split["topic"]])  # log time
        segs = [(m, (marks[i + 1] - 1) if i + 1 < len(marks) else allt[-1]) for i, m in enumerate(marks)]
    else:
        segs = [(allt[0], allt[-1])]
    expect, lags, stale = [], [[] for _ in feats], [0] * len(feats)
    total = 0
    for a, b in segs:
        rows = []
        for k in range(int(np.floor((b - a) / step)) + 1):
            t = a + int(round(k * step))
            total += 1
            pick, ok = [], True
            for i in range(len(feats)):
                j = bisect.bisect_right(times[i], t)
                if j == 0 or t - times[i][j - 1] > max_age * 1e9:
                    stale[i] += 1
                    ok = False
                    continue
                pick.append(j - 1)
            if ok:
                rows.append((t, pick))
                for i in range(len(feats)):
                    lags[i].append((t - times[i][pick[i]]) / 1e6)
        if rows:
            expect.append(rows)
    m = json.load(open(os.path.join(store, "manifest.json")))
    frames = pa.concat_tables([pq.read_table(p) for p in sorted(glob.glob(os.path.join(store, "frames/part-*.parquet")))])
    eps = pq.read_table(os.path.join(store, "episodes.parquet")).to_pylist()
    assert [e["length"] for e in eps] == [len(r) for r in expect], ([e["length"] for e in eps], [len(r) for r in expect])
    epi = frames.column("episode_index").to_numpy()
    mf = {f["name"]: f for f in m["features"]}
    jpeg_err = []
    for ei, rows in enumerate(expect):
        sel = np.where(epi == ei)[0]
        ts = frames.column("timestamp").to_numpy()[sel]
        assert np.allclose(ts, [(t - rows[0][0]) / 1e9 for t, _ in rows]), ei
        for i, fm in enumerate(feats):
            f = mf[fm["name"]]
            col = frames.column(fm["name"]).combine_chunks().slice(int(sel[0]), len(sel))
            if f["kind"] == "image":
                wd = col.type.byte_width
                got = np.frombuffer(col.buffers()[1], np.uint8)[col.offset * wd:(col.offset + len(col)) * wd].reshape(len(sel), H, W, 3)
                for r, (_, pick) in enumerate(rows):
                    ref, lossy = image(per[i][pick[i]][1])
                    if lossy:
                        d = np.abs(got[r].astype(int) - ref.astype(int))
                        jpeg_err.append(d.mean())
                        assert d.mean() < 2.0 and d.max() <= 48, (fm["name"], ei, r, d.mean(), d.max())
                    else:
                        assert np.array_equal(got[r], ref), (fm["name"], ei, r)
            else:
                got = col.flatten().to_numpy(zero_copy_only=False).reshape(len(sel), -1)
                ref = np.array([numbers(per[i][pick[i]][1], fm) for _, pick in rows], dtype=np.float32)
                assert np.array_equal(got, ref), (fm["name"], ei)
    rep = m["env"]["mcap"]["sync_report"]
    assert rep["ticks"] == total and rep["kept_ticks"] == sum(len(r) for r in expect), (rep["ticks"], total)
    for i, fm in enumerate(feats):
        r = rep["features"][fm["name"]]
        assert r["stale_ticks"] == stale[i], (fm["name"], r["stale_ticks"], stale[i])
        assert abs(r["lag_ms_p50"] - np.percentile(lags[i], 50)) < 1e-6, fm["name"]
        assert abs(r["lag_ms_p95"] - np.percentile(lags[i], 95)) < 1e-6, fm["name"]
        assert r["messages"] == len(per[i])
    print(f"OK {len(expect)} episodes, {sum(len(r) for r in expect)} frames, {total - sum(len(r) for r in expect)} stale ticks dropped"
          + (f", jpeg mean abs err {np.mean(jpeg_err):.2f}" if jpeg_err else ""))


if __name__ == "__main__":
    if sys.argv[1] == "make":
        {"ros2": make_ros2, "ros2_nan": lambda out: make_ros2(out, nan=True), "json": make_json,
         "protobuf": make_protobuf}[sys.argv[3]](sys.argv[2])
    else:
        check(sys.argv[2], sys.argv[3], sys.argv[4])
