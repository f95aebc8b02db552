"""Generate a simulated dataset in the layout of real recordings (see docs/data-contract.md).

    <root>/manifest.csv                      one row per episode
    <root>/dataset.json                      profile, seed, options, generator version
    <root>/episodes/<episode>/video.mp4      RGB, H.264, 15 FPS
    <root>/episodes/<episode>/robot_bag/     ROS 2 bag (robot.bag with --bag-format ros1)
    <root>/episodes/<episode>/labels.csv     frame, t_s, action, anomaly, anomaly_type
    <root>/episodes/<episode>/scene_graph.json        noisy triplets per frame
    <root>/episodes/<episode>/scene_graph_clean.json  the simulator's true triplets
    <root>/episodes/<episode>/sim_state.csv  ground-truth poses (simulator only)
    <root>/episodes/<episode>/info.json      what happened (simulator only)

The dataset is built in `<root>.partial/` and renamed when complete; an interrupted run resumes there.
"""
from __future__ import annotations

import json
import os
import shutil
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from .. import __version__, provenance
from .. import paths
from ..ingest.contract import (BAG_FORMATS, LABEL_COLUMNS, LABELS, MANIFEST, MANIFEST_COLUMNS, SCENE_GRAPH,
                               SCENE_GRAPH_CLEAN, SIM_INFO, SIM_STATE, VIDEO, bag_path)
from ..ingest.graphs import frame_matrices
from ..lifetime import die_with_parent
from . import franka
from .config import SceneConfig
from .episode import simulate
from .recording import Recording
from .spec import EpisodeSpec
from .participants import PROFILES, plan_episodes
from .scene_graph import GeneratorNoise, clip_distance
from .writers import VideoWriter, write_csv, write_robot_bag, write_scene_graph

CLOCK_ORIGIN_S = 1_767_225_600  # 2026-01-01T00:00:00Z: episodes are recorded an hour apart from here


@dataclass(frozen=True)
class Options:
    profile: str = "default"
    seed: int = 0
    bag_format: str = "ros2"
    width: int | None = None
    height: int | None = None
    scene: SceneConfig = SceneConfig()  # the lab: camera, lighting, layout, people, robot speed, sensor and
    # scene-graph noise (config.py; `simulate --scene FILE` and the noise flags)
    workers: int | None = None

    def validate(self) -> None:
        if self.profile not in PROFILES:
            raise ValueError(f"unknown profile {self.profile!r}; choose one of {sorted(PROFILES)}")
        if self.bag_format not in BAG_FORMATS:
            raise ValueError(f"unknown bag format {self.bag_format!r}; choose one of {list(BAG_FORMATS)}")
        for name in ("width", "height"):
            v = getattr(self, name)
            if v is not None and (v < 32 or v % 2):
                raise ValueError(f"--{name} must be an even number of pixels >= 32, got {v}")
        self.scene.validate(f"scene {self.scene.name!r}")
        if self.workers is not None and self.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {self.workers}")

    def identity(self) -> dict:
        """What decides the dataset's content (workers do not)."""
        d = asdict(self)
        d.pop("workers")
        d["scene"] = self.scene.as_dict()
        return d


def _to_video_time(info: dict, video_start: float) -> dict:
    """The simulator's event times (`*_t`, s of sim time) as `*_s`, seconds from the first frame."""
    out = {}
    for k, v in info.items():
        if k.endswith("_t"):
            out[k[:-2] + "_s"] = round(v - video_start, 6)
        elif k == "grasps":
            out[k] = [{"t_s": round(g["t"] - video_start, 6), "ok": g["ok"]} for g in v]
        elif k == "planned_end_s":
            out[k] = round(v - video_start, 6)
        else:
            out[k] = v
    return out


def generate_episode(spec: EpisodeSpec, folder: Path, opts: Options, clock_s: int) -> dict:
    """Simulate one episode into `folder` (which must not exist) and return its manifest row."""
    t0 = time.perf_counter()
    with paths.atomic_write(folder) as tmp:
        tmp.mkdir(parents=True)
        _write_episode(spec, tmp, opts, clock_s, t0)
    return manifest_row(folder, opts)


def _write_episode(spec: EpisodeSpec, tmp: Path, opts: Options, clock_s: int, t0: float) -> None:
    writer = VideoWriter(tmp / VIDEO, spec.fps, spec.width, spec.height)
    rec = simulate(spec, writer.write)
    writer.close()
    clock_ns = clock_s * 1_000_000_000
    stamps = [clock_ns + int(round(t * 1e9)) for t in rec.sensor_t]
    tau_j, bias = measured_torques(rec, spec)
    write_robot_bag(bag_path(tmp, opts.bag_format), opts.bag_format, stamps,
                    {"position": rec.q, "velocity": rec.dq, "effort": tau_j},  # franka_ros publishes tau_J as effort
                    {"position": rec.finger_q, "velocity": rec.finger_dq, "effort": rec.finger_tau},
                    franka_fields(rec, tau_j))
    video_start = rec.frame_t[0]
    kind = spec.anomaly or ""
    write_csv(tmp / LABELS, LABEL_COLUMNS,
              [(i, f"{t - video_start:.6f}", a, int(an), kind if an else "")
               for i, (t, a, an) in enumerate(zip(rec.frame_t, rec.actions, rec.anomalous))])
    noise = GeneratorNoise(spec.scene, np.random.default_rng([spec.seed, 1]))
    noisy = [noise(g) for g in rec.graphs]
    write_scene_graph(tmp / SCENE_GRAPH, spec.fps, rec.frame_t, video_start, noisy)
    write_scene_graph(tmp / SCENE_GRAPH_CLEAN, spec.fps, rec.frame_t, video_start, rec.graphs)
    t_g, m_clean = frame_matrices(tmp / SCENE_GRAPH_CLEAN)
    sg_distance = clip_distance(t_g, m_clean, frame_matrices(tmp / SCENE_GRAPH)[1])
    write_csv(tmp / SIM_STATE, ("frame", "t_s", "cup_x", "cup_y", "cup_z", "grasp_x", "grasp_y", "grasp_z",
                                      "person_x", "person_y", "person_z"),
              [(i, f"{t - video_start:.6f}", *(f"{v:.5f}" for v in p)) for i, (t, p) in enumerate(zip(rec.frame_t, rec.poses))])
    onset = "" if rec.anomaly_onset_t is None else f"{max(rec.anomaly_onset_t - video_start, 0.0):.6f}"
    info = {"episode": spec.episode, "participant": spec.participant.pid, "trial": spec.trial, "seed": spec.seed,
            "anomaly_type": kind or None, "anomaly_onset_s": float(onset) if onset else None,
            "truncated": rec.truncated, "frames": len(rec.frame_t), "sensor_samples": len(rec.sensor_t),
            "sensor_end_s": round(rec.sensor_t[-1] - video_start, 6), "scene": spec.scene.as_dict(),
            "scene_graph_clip_distance": sg_distance,
            "torque_bias_mean_nm": np.round(bias.mean(0), 4).tolist(),
            "sensor_hz": spec.sensor_hz, "fps": spec.fps, "video_start_s": clock_s + video_start,
            "bag_start_s": clock_s + rec.sensor_t[0], "bag_end_s": clock_s + rec.sensor_t[-1],
            "participant_profile": asdict(spec.participant),
            **_to_video_time(rec.info, video_start), "generation_s": round(time.perf_counter() - t0, 3)}
    with open(tmp / SIM_INFO, "w") as f:
        json.dump(info, f, indent=1, default=float)


def manifest_row(folder: Path, opts: Options) -> dict:
    """The manifest row of a finished episode folder, from its info.json."""
    info = json.loads((folder / SIM_INFO).read_text())
    rel = Path("episodes") / folder.name
    onset = info["anomaly_onset_s"]
    return {"episode": folder.name, "participant": info["participant"], "trial": info["trial"],
            "video": str(rel / VIDEO), "video_start_s": f"{info['video_start_s']:.6f}",
            "bag": str(bag_path(rel, opts.bag_format)), "scene_graph": str(rel / SCENE_GRAPH),
            "labels": str(rel / LABELS), "anomaly_type": info["anomaly_type"] or "",
            "anomaly_onset_s": "" if onset is None else f"{onset:.6f}",
            "duration_s": f"{info['frames'] / info['fps']:.6f}", "scene_graph_clean": str(rel / SCENE_GRAPH_CLEAN),
            "scene": info.get("scene", {}).get("name", "")}


def measured_torques(rec: Recording, spec: EpisodeSpec) -> tuple[np.ndarray, np.ndarray]:
    """(tau_J, its drifting bias): the applied torques through the scene's sensor model, from the episode's
    own stream (the same trial without its failure gets the same noise on the samples they share)."""
    S = spec.scene
    return franka.measure_torques(np.asarray(rec.tau).reshape(-1, 7), np.asarray(rec.sensor_t), S.torque_noise,
                                  S.torque_bias, S.torque_bias_tau_s, S.torque_quantum,
                                  np.random.default_rng([spec.seed, 2]))


def franka_fields(rec: Recording, tau_j: np.ndarray) -> dict:
    """The FrankaState fields the simulator knows, per sample."""
    q, dq = np.asarray(rec.q), np.asarray(rec.dq)
    t = np.asarray(rec.sensor_t)
    dtau = np.vstack([np.zeros((1, 7)), np.diff(tau_j, axis=0) / np.diff(t)[:, None]]) if len(t) > 1 else np.zeros_like(tau_j)
    wrench = np.asarray(rec.wrench)
    tau_ext = franka.estimate_external_torques(np.asarray(rec.tau_ext).reshape(-1, 7), t,
                                               tau_j - np.asarray(rec.tau).reshape(-1, 7))
    m = np.full(len(t), franka.HAND_MASS)
    return {"q": q, "q_d": np.asarray(rec.q_d), "dq": dq, "dq_d": np.asarray(rec.dq_d), "theta": q, "dtheta": dq,
            "tau_J": tau_j, "dtau_J": dtau, "tau_J_d": np.asarray(rec.tau), "O_F_ext_hat_K": wrench,
            "K_F_ext_hat_K": wrench, "tau_ext_hat_filtered": tau_ext, "O_T_EE": np.asarray(rec.ee_pose), "O_T_EE_d": np.asarray(rec.ee_pose),
            "m_ee": m, "m_total": m, "time": t - t[0] if len(t) else t, "control_command_success_rate": np.ones(len(t)),
            "robot_mode": np.asarray(rec.robot_mode)}


def _work(args):
    spec, folder, opts, clock_s = args
    t0 = time.perf_counter()
    row = generate_episode(spec, folder, opts, clock_s)
    return row, time.perf_counter() - t0


def _open_partial(out: Path, opts: Options) -> Path:
    """`<out>.partial`, the build folder: resumed when it was started with the same generator and options (its
    episodes killed half-way removed), else started afresh; dataset.json records the commit that started it."""
    partial = out.with_name(out.name + ".partial")
    ident = {"generator": __version__, **opts.identity()}
    cfg_file = partial / "dataset.json"
    record = {**ident, "commit": provenance.commit()}  # the commit that made it: `git checkout` it to make it again
    if partial.exists():
        try:
            done = json.loads(cfg_file.read_text())
            same = {k: v for k, v in done.items() if k != "commit"} == ident
            record["commit"] = done.get("commit", record["commit"])  # resumed: the commit that started it
        except (OSError, ValueError, AttributeError):
            same = False
        if not same:
            shutil.rmtree(partial)
            record["commit"] = provenance.commit()
    (partial / "episodes").mkdir(parents=True, exist_ok=True)
    for stale in (partial / "episodes").glob(".*.tmp*"):  # an episode killed half-way (kill -9): start it again
        shutil.rmtree(stale, ignore_errors=True)
    cfg_file.write_text(json.dumps(record, indent=1))
    return partial


def _publish(partial: Path, out: Path) -> None:
    """`<out>.partial` becomes `out` in one rename (an old dataset moved aside first), so a kill at any moment
    leaves either the finished dataset or a partial one that resumes."""
    if out.exists():
        old = out.with_name(out.name + ".old")
        shutil.rmtree(old, ignore_errors=True)
        os.replace(out, old)
        os.replace(partial, out)
        shutil.rmtree(old)
    else:
        os.replace(partial, out)


def generate_dataset(out: Path, opts: Options, force: bool = False, progress: bool = True) -> dict:
    """Generate every episode of `opts.profile` into `out`. Returns timings."""
    opts.validate()
    out = Path(out).resolve()
    if out.exists() and not force:
        raise FileExistsError(f"{out} exists; pass --force to replace it")
    partial = _open_partial(out, opts)
    specs = plan_episodes(opts.profile, opts.seed, opts.width, opts.height, scene=opts.scene)
    rows, todo, times = {}, [], {}
    for i, spec in enumerate(specs):
        folder = partial / "episodes" / spec.episode
        if (folder / SIM_INFO).exists():
            rows[spec.episode] = manifest_row(folder, opts)  # done before an interruption
        else:
            shutil.rmtree(folder, ignore_errors=True)
            todo.append((spec, folder, opts, CLOCK_ORIGIN_S + 3600 * i))
    workers = opts.workers or min(len(todo) or 1, os.cpu_count() or 1)
    t0 = time.perf_counter()
    bar = tqdm(total=len(specs), initial=len(rows), desc=f"simulate {opts.profile}", unit="episode", disable=not progress)
    if workers == 1:
        for args in todo:
            row, dt = _work(args)
            rows[row["episode"]], times[row["episode"]] = row, dt
            bar.update()
    else:
        with ProcessPoolExecutor(max_workers=workers, initializer=die_with_parent, initargs=(os.getpid(),)) as pool:
            for fut in as_completed([pool.submit(_work, a) for a in todo]):
                row, dt = fut.result()
                rows[row["episode"]], times[row["episode"]] = row, dt
                bar.update()
    bar.close()
    write_csv(partial / MANIFEST, MANIFEST_COLUMNS, [[rows[s.episode][c] for c in MANIFEST_COLUMNS] for s in specs])
    _publish(partial, out)
    return {"episodes": len(specs), "generated": len(todo), "workers": workers,
            "total_s": time.perf_counter() - t0, "episode_s": times, "suspect": suspect_episodes(out)}


def suspect_episodes(root: Path) -> dict[str, str]:
    """The episodes of a simulated dataset whose physics contradicts their label, each with why: a normal episode
    whose arm passed a joint limit or moved faster than a joint's speed limit (a real Panda stops there:
    joint_position_limits_violation, joint_velocity_violation) or whose grasp closed
    on nothing (its script aborted), and a failure episode whose failure never happened (no onset: its frames are
    all labelled normal, so the pipeline counts it as a normal recording). Only what an episode's info.json records
    is checked."""
    out = {}
    for info_file in sorted(Path(root).glob(f"episodes/*/{SIM_INFO}")):
        info, why = json.loads(info_file.read_text()), []
        if info["anomaly_type"]:
            if info.get("anomaly_onset_s") is None:
                why.append(f"planned {info['anomaly_type']} never happened (no onset)")
        else:
            exc = info.get("joint_limit_excursion_rad") or [0.0]
            if max(exc) > 0:
                why.append(f"joint {int(np.argmax(exc)) + 1} passed its limit by {max(exc):.3f} rad")
            speed = info.get("joint_speed_ratio") or [0.0]
            if max(speed) > 1:
                why.append(f"joint {int(np.argmax(speed)) + 1} moved at {max(speed):.2f} times its speed limit")
            if not all(g.get("ok", True) for g in info.get("grasps", [])):
                why.append("a grasp closed on nothing")
        if why:
            out[info_file.parent.name] = "; ".join(why)
    return out
