"""Peak memory and time of long inputs: a 30-minute recording through `prepare` and extraction, and a bag
of 10^7 messages through prepare's sensor step; the memory check refusing that bag when it does not fit.

Each step runs in a fresh process; its peak resident memory is the kernel's (ru_maxrss). The
recordings are synthetic, written here in the data contract's layout (a moving test pattern as H.264, the
arm's JointState at `--sensor-hz` and the gripper's at 30 Hz in a ROS 2 bag, a scene-graph sidecar, per-frame
labels); a short recording beside the long one shows which peaks grow with the input and which stay put.
`python bench/bench_resources.py [--minutes 30] [--short-minutes 5] [--messages 10000000] [--work DIR]`;
writes results/bench/resources.csv. The data goes to --work (default results/bench/resources_data, reused
when already there; several GB for 10^7 messages)."""
from __future__ import annotations

import argparse
import json
import os
import shutil
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from common import machine, write_table
from tqdm import tqdm

from madri_core import paths
from madri_core.ingest.contract import (ARM_NAMES, ARM_TOPIC, FINGER_NAMES, GRIPPER_TOPIC, JOINT_STATE, LABELS,
                                        MANIFEST, SCENE_GRAPH, SIDECAR_FORMAT, VIDEO)
from madri_core.vocab import ACTIONS

ROOT = Path(__file__).resolve().parent.parent
GRIPPER_HZ = 30


def _templates(store, names, k: int, rng) -> list[bytearray]:
    """k serialised JointState messages with random values; their stamps are patched in per message."""
    JS = store.types[JOINT_STATE]
    Header, Time = store.types["std_msgs/msg/Header"], store.types["builtin_interfaces/msg/Time"]
    out = []
    for _ in range(k):
        v = rng.normal(size=(3, len(names)))
        msg = JS(header=Header(stamp=Time(sec=0, nanosec=0), frame_id=""), name=list(names),
                 position=v[0], velocity=v[1], effort=v[2])
        out.append(bytearray(store.serialize_cdr(msg, JOINT_STATE)))
    return out


def write_bag(path: Path, seconds: float, arm_hz: float, seed: int) -> int:
    """A ROS 2 bag of `seconds`: the arm at arm_hz, the gripper at 30 Hz. CDR puts the header's stamp right
    after the 4-byte encapsulation header, so each message is a template with its stamp written in (checked)."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_HUMBLE)
    rng = np.random.default_rng(seed)
    arm, grip = _templates(store, ARM_NAMES, 64, rng), _templates(store, FINGER_NAMES, 64, rng)
    probe = bytearray(arm[0])
    struct.pack_into("<iI", probe, 4, 12, 345)
    st = store.deserialize_cdr(bytes(probe), JOINT_STATE).header.stamp
    assert (st.sec, st.nanosec) == (12, 345), "the JointState layout is not the one this writer patches"
    n_arm, n_grip = int(seconds * arm_hz), int(seconds * GRIPPER_HZ)
    events = np.concatenate([np.round(np.arange(n_arm) * 1e9 / arm_hz), np.round(np.arange(n_grip) * 1e9 / GRIPPER_HZ)])
    which = np.concatenate([np.zeros(n_arm, np.int8), np.ones(n_grip, np.int8)])
    order = np.argsort(events, kind="stable")
    t_start = 1_700_000_000 * 10 ** 9
    tmp = path.with_name(path.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)  # a write killed half-way
    with Writer(tmp, version=9) as w:
        conns = [w.add_connection(ARM_TOPIC, JOINT_STATE, typestore=store),
                 w.add_connection(GRIPPER_TOPIC, JOINT_STATE, typestore=store)]
        pools = [arm, grip]
        for j, i in enumerate(tqdm(order, desc=f"write {path.name}", unit="msg", unit_scale=True, mininterval=2)):
            ns = t_start + int(events[i])
            raw = pools[which[i]][j % 64]
            struct.pack_into("<iI", raw, 4, ns // 10 ** 9, ns % 10 ** 9)
            w.write(conns[which[i]], ns, bytes(raw))
    tmp.rename(path)
    return n_arm + n_grip


def write_recording(root: Path, minutes: float, fps: int, width: int, height: int, arm_hz: float, seed: int) -> dict:
    """One recording of `minutes` in the manifest layout, under root/ (skipped when its manifest exists)."""
    from madri_core.sim.writers import VideoWriter, write_csv
    info_f = root / "bench_info.json"
    if (root / MANIFEST).exists() and info_f.exists():
        return json.loads(info_f.read_text())
    root.mkdir(parents=True, exist_ok=True)
    ep = root / "long"
    ep.mkdir(exist_ok=True)
    n = int(minutes * 60 * fps)
    yy, xx = np.mgrid[0:height, 0:width]
    base = ((xx * 3 + yy * 2) % 256).astype(np.uint8)
    vw = VideoWriter(ep / VIDEO, fps, width, height)
    for i in tqdm(range(n), desc=f"write {minutes:g}-min video", unit="frame", mininterval=2):
        g = np.roll(base, i % width, axis=1)
        vw.write(np.stack([g, np.roll(g, i % height, axis=0), 255 - g], axis=-1))
    vw.close()
    t = np.arange(n) / fps
    # the task script's actions in turn, 20 s each; the scene graph: the person holding the cup, now and then
    actions = [ACTIONS[int(s // 20) % len(ACTIONS)] for s in t]
    write_csv(ep / LABELS, ["frame", "t_s", "action", "anomaly", "anomaly_type"],
              [(i, f"{t[i]:.6f}", actions[i], 0, "") for i in range(n)])
    frames = [{"frame": i, "t_s": round(float(t[i]), 6),
               "triplets": [["person", "holding", "cup/glass/bottle", 0.9]] if (i // fps) % 3 else [["person", "looking_at", "cup/glass/bottle", 0.7]]}
              for i in range(n)]
    (ep / SCENE_GRAPH).write_text(json.dumps({"format": SIDECAR_FORMAT, "fps": fps, "frames": frames}, separators=(",", ":")))
    shutil.rmtree(ep / "robot_bag", ignore_errors=True)  # a run killed after the bag, before the manifest
    msgs = write_bag(ep / "robot_bag", minutes * 60 + 1, arm_hz, seed)
    write_csv(root / MANIFEST, ["episode", "participant", "trial", "video", "video_start_s", "bag", "scene_graph",
                                "labels", "anomaly_type", "anomaly_onset_s", "duration_s"],
              [("long", "P1", 1, f"long/{VIDEO}", "1700000000.0", "long/robot_bag", f"long/{SCENE_GRAPH}",
                f"long/{LABELS}", "", "", f"{n / fps:.6f}")])
    info = {"minutes": minutes, "frames": n, "fps": fps, "size": f"{width}x{height}", "messages": msgs,
            "video_mb": (ep / VIDEO).stat().st_size / 1e6,
            "bag_mb": sum(f.stat().st_size for f in (ep / "robot_bag").iterdir()) / 1e6}
    with paths.atomic_write(info_f) as tmp:  # written last: its presence says the recording is complete
        tmp.write_text(json.dumps(info))
    return info


def measure(code: str, env: dict | None = None) -> dict:
    """Run `code` in a fresh interpreter: wall seconds, peak RSS (MiB), exit status, its last stderr line."""
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env={**os.environ, "PYTHONPATH": str(ROOT), **(env or {})}, text=True)
    out, err = proc.communicate()
    # each step prints its own peak (getrusage(RUSAGE_SELF).ru_maxrss at its end) as the last JSON line
    wall = time.perf_counter() - t0
    lines = [ln for ln in out.splitlines() if ln.startswith("{")]
    got = json.loads(lines[-1]) if lines else {}
    return {"wall_s": wall, "rc": proc.returncode, **got, "message": (err.strip().splitlines() or [""])[-1]}


PREPARE = """
import json, resource, time
from pathlib import Path
from madri_core import params as P
from madri_core.ingest import table
p = P.load('default.yaml')
t0 = time.perf_counter()
t = table.build(Path({root!r}), p, progress=False)
wall = time.perf_counter() - t0
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
import tempfile
with tempfile.TemporaryDirectory() as d:
    t.to_parquet(Path(d) / "t")  # what prepare's cache holds
    out_mb = sum(f.stat().st_size for f in Path(d).rglob("*") if f.is_file()) / 1e6
print(json.dumps({{"step_s": wall, "clips": len(t), "issues": len(t.errors()), "peak_mib": peak, "output_mb": out_mb}}))
"""

EXTRACT = """
import json, resource, time
from pathlib import Path
import torch
from madri_core import params as P, features as fx
from madri_core.ingest import table
from madri_core.ingest.preprocess import Preprocess
from madri_core.models.swin import build_backbone
p = P.load('default.yaml')
t = table.build(Path({root!r}), p, progress=False)
after_table = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
torch.manual_seed(0)
model, _ = build_backbone(p, 7)
model.eval()
t0 = time.perf_counter()
f, timing = fx.extract(model, t, Preprocess.from_params(p), mode=p['extract_mode'], progress=False)
print(json.dumps({{"step_s": time.perf_counter() - t0, "clips": len(f), "table_peak_mib": after_table,
                   "peak_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                   "output_mb": f.nbytes / 1e6}}))  # the feature cache's array
"""

BAG = """
import json, resource, time
from pathlib import Path
import numpy as np
from madri_core import params as P
from madri_core.ingest.sensors import read_streams, sensor_block, time_range
p = P.load('default.yaml')
def rss_mib():  # resident now (ru_maxrss is the peak so far, which start-up may have set)
    return next(int(l.split()[1]) for l in open('/proc/self/status') if l.startswith('VmRSS')) / 1024
before = rss_mib()
t0 = time.perf_counter()
streams = read_streams(Path({bag!r}), p['sensor_channels'])
read_s = time.perf_counter() - t0
a, b = time_range(streams)
n = 0
for s in np.arange(a, b - 32 / 15, 32 / 15):
    sensor_block(streams, s, s + 32 / 15, p['sensor_bins'], p['sensor_max_gap_s'])
    n += 1
print(json.dumps({{"step_s": time.perf_counter() - t0, "read_s": read_s, "clips": n, "start_mib": before,
                   "samples": int(sum(len(s.stamps) for s in streams)),
                   "arrays_mib": sum(s.stamps.nbytes + s.values.nbytes for s in streams) / 2 ** 20,
                   "peak_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}}))
"""


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--minutes", type=float, default=30)
    ap.add_argument("--short-minutes", type=float, default=5)
    ap.add_argument("--messages", type=float, default=1e7, help="the large bag's messages (arm at 1 kHz + gripper)")
    ap.add_argument("--fps", type=int, default=30)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--sensor-hz", type=float, default=1000, help="the arm's JointState rate in the recordings")
    ap.add_argument("--work", default=str(paths.bench_dir() / "resources_data"))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    work = Path(args.work).resolve()
    rows = []
    for minutes in (args.short_minutes, args.minutes):
        root = work / f"rec_{minutes:g}min"
        info = write_recording(root, minutes, args.fps, args.width, args.height, args.sensor_hz, args.seed)
        what = f"{minutes:g} min {info['size']}@{info['fps']} ({info['video_mb']:.0f} MB), bag {info['messages']:,} msgs"
        for step, code in (("prepare (clip table)", PREPARE), ("prepare + extract (default backbone)", EXTRACT)):
            r = measure(code.format(root=str(root)))
            rows.append({"step": step, "input": what, **r})
            print(rows[-1], flush=True)
    # the large bag: prepare's sensor step (read, then every clip's block)
    seconds = args.messages / (args.sensor_hz + GRIPPER_HZ)
    bag = work / f"bag_{args.messages:.0e}" / "robot_bag"
    if not bag.exists():
        bag.parent.mkdir(parents=True, exist_ok=True)
        write_bag(bag, seconds, args.sensor_hz, args.seed)
    mb = sum(f.stat().st_size for f in bag.iterdir()) / 1e6
    what = f"bag {args.messages:,.0f} msgs ({mb:.0f} MB, {seconds / 3600:.1f} h)"
    r = measure(BAG.format(bag=str(bag)))
    rows.append({"step": "bag: read + sensor blocks", "input": what, **r})
    if r.get("samples"):
        rows[-1]["bytes_per_message"] = (r["peak_mib"] - r["start_mib"]) * 2 ** 20 / r["samples"]
    print(rows[-1], flush=True)
    # the same bag on a machine with a quarter of the memory it needs: refused before reading
    need = 2 * args.messages * (7 + 2) * 8
    r = measure(BAG.format(bag=str(bag)), env={"MADRI_MEMORY_LIMIT": str(int(need / 4))})
    rows.append({"step": "bag, MADRI_MEMORY_LIMIT = need/4", "input": what, **r})
    print(rows[-1], flush=True)
    for row in rows:
        row.update(machine())
    write_table("resources", rows)


if __name__ == "__main__":
    main()
