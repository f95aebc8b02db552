"""Live monitoring: frames, robot state and scene graphs in, one decision per clip out.

    m = Monitor(bundle.load(DIR), video_start_s=...)
    m.push_joint_state(t, position, effort, topic=...)   # or push_sensor(topic, t, {field: values})
    m.push_scene_graph(t_video, triplets)                # [(subject, predicate, object, score)]
    for d in m.push_frame(t_video, rgb):                 # every clip this frame completes
        print(d)
    m.close()                                            # the end of the stream: the final clips

Clips are cut causally (ingest.clips.ClipCutter) with the bundle's stride: a clip is decided as soon as
the frame after its last tick arrives (one frame period later). Each decision scores the clip with the
bundled detector of the modalities it has: the arm's streams count when every sensor bin of the clip has
a sample (the batch rule, ingest.sensors.sensor_block), the scene graph when a frame of it falls in the
clip. Every clip also carries its `silence` block (each stream's longest gap its end can see, ingest.gaps),
its `dynamics` (each sensor channel's fast motion, ingest.sensors.dynamics_block), the torques and the arm's
motion on the clip's grid (`effort`, `motion`: ingest.sensors.grid_blocks), its decoded `phase` and the
seconds spent in it (`context`): a fused bundle scores every clip with the blocks it has, and a stream that
stopped is evidence, not a fallback. Its features are computed by the same code as the batch pipeline, so a
recording monitored at stride S gives the clip scores of the batch pipeline on a clip table cut at stride S.

Times: frames and scene graphs on the video's clock (seconds since its first frame), sensor messages on
the recording clock; `video_start_s` is the recording-clock time of the first frame (the manifest's
`video_start_s`)."""
from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from ..ingest.clips import ClipCutter, ClipSpec
from ..ingest.gaps import longest_gap
from ..ingest.sensors import GRID_BLOCKS, Stream, _clean, dynamics_block, grid_blocks, parse_channels, sensor_block
from ..modalities import SEQUENCE, dynamics_group, sensor_group
from .bundle import StreamEvidence
from .calibrate import DetectorWindows

SILENT_S = 0.5  # a stream with no message for this long (recording clock) is reported silent


@dataclass
class Decision:
    clip: int                 # index of the clip in the stream
    start_s: float            # video clock
    end_s: float
    score: float
    p_value: float
    alarm: bool
    detector: str             # the bundled detector that scored it (its modalities)
    missing: list             # the bundle's modalities this clip lacked
    fired: str                # the modality with the largest share of the reconstruction error (fused: of the evidence)
    shares: dict              # modality -> share of the error (fused: of the evidence, -log10 p)
    errors: dict              # modality -> mean absolute reconstruction error of its block (fused: -log10 p)
    action: str               # the online-decoded action
    latency_s: float          # wall time from the frame that completed the clip to the decision
    rule: dict = field(default_factory=dict)
    enrolled: bool = False    # the p-value was taken on the operator's enrolment map (live/enrol.py)

    def to_dict(self) -> dict:
        return {"type": "clip", **self.__dict__}

    def line(self) -> str:
        flag = "ALARM" if self.alarm else "     "
        miss = f"  (without {', '.join(self.missing)})" if self.missing else ""
        miss += "  (enrolled)" if self.enrolled else ""
        return (f"{self.end_s:8.2f} s  {flag}  score {self.score:8.4f}  p {self.p_value:.4f}  {self.detector:32s} "
                f"fired: {self.fired} {100 * self.shares.get(self.fired, 0):3.0f} %  action: {self.action:14s} "
                f"{1000 * self.latency_s:6.1f} ms{miss}")


class _Buffer:
    """Recent samples of one sensor channel group (recording clock), trimmed to what a clip needs."""

    def __init__(self, keep_s: float):
        self.stamps, self.values, self.keep_s = deque(), deque(), keep_s
        self.last_dropped: float | None = None  # the newest stamp trimmed away: where a silence began

    def add(self, t: float, v) -> None:
        self.stamps.append(float(t))
        self.values.append(np.atleast_1d(np.asarray(v, np.float64)))

    def trim(self, now: float) -> None:
        while self.stamps and self.stamps[0] < now - self.keep_s:
            self.last_dropped = self.stamps.popleft()
            self.values.popleft()

    def gap(self, t0: float, t1: float) -> float:
        """The stream's longest gap in [t0, t1] (ingest.gaps.longest_gap); NaN if it never published."""
        if not self.stamps and self.last_dropped is None:
            return float("nan")
        s = ([] if self.last_dropped is None else [self.last_dropped]) + list(self.stamps)
        return longest_gap(np.sort(np.asarray(s)), t0, t1)

    def stream(self, name: str) -> Stream | None:
        if not self.stamps:
            return None
        s, v = _clean(np.asarray(self.stamps), np.stack(self.values))
        return Stream(name, "", s, v)


class Monitor:
    def __init__(self, bundle, stride: int | None = None, video_start_s: float = 0.0, topics=None,
                 silent_s: float = SILENT_S, enrolment=None, score_all: bool = False):
        """`enrolment`: an operator's map (live/enrol.py) applied before each p-value; `score_all`: every
        bundled detector scores every clip it can (`all_scores`, what enrolment measures)."""
        from ..ingest.preprocess import Preprocess
        self.bundle = bundle
        pre = bundle.meta["preprocess"]
        self.stride = int(stride or pre["stride"])
        self.spec = ClipSpec(pre["clip_frames"], self.stride, pre["fps"], pre["partial_clip"])
        self.pre = Preprocess(pre["resize"], pre["crop"], pre["frames_kept"], pre.get("grayscale", False),
                              pre.get("normalize", True))
        mode = bundle.meta["backbone"]["inference_mode"]
        self.bf16 = mode.startswith("bf16")
        self.backbone = bundle.backbone
        if "sdpa" in mode:  # the fused window attention, as extraction uses it (compile: the eager model)
            import copy

            from ..models.fast_attention import use_sdpa
            self.backbone = use_sdpa(copy.deepcopy(bundle.backbone)).eval()
        self._openvino = None
        if mode == "openvino":  # converted and compiled here, not on the first clip (seconds; ~1 min at paper size)
            import torch

            from ..features import runner
            self._openvino = runner(bundle.backbone, "openvino", logits=True)
            self._openvino(torch.zeros(1, 3, self.pre.frames_kept, self.pre.crop, self.pre.crop))
        self.video_start_s = float(video_start_s)
        self._sensors(bundle.meta["sensor"], pre["clip_frames"] / pre["fps"])
        if topics is not None:
            self.select_topics(topics)
        objs, preds = bundle.meta["scene_graph"]["objects"], bundle.meta["scene_graph"]["predicates"]
        self.oi, self.pi = {o: i for i, o in enumerate(objs)}, {p: i for i, p in enumerate(preds)}
        self.sg_t, self.sg_m = deque(), deque()
        self.sg_keep = pre["clip_frames"] / pre["fps"] + 1.0
        self.sg_times, self.frame_times = _Buffer(self.sg_keep), _Buffer(self.sg_keep)  # video clock, for gaps
        self.runs: dict = {}  # per filter: the decoded script position and where its run of clips began
        self.previous: dict = {}  # per filter: its last clip's vision features (the `sequence` block)
        self.cutter = ClipCutter(self.spec)
        self.n_clips = 0
        self.windows = DetectorWindows()  # the k-of-n window, restarted when another detector takes over
        self.evidence = StreamEvidence()  # each detector's recent block p-values, for evidence over time
        # online action: one forward filter per clip phase (start mod the trained stride), so each filter
        # sees the non-overlapping clip sequence the grammar was fitted on
        self.phases = max(1, pre["trained_clip_stride"] // self.stride)
        self.beliefs: dict = {}
        self.classes = bundle.meta["backbone"]["classes"]
        self.last_seen = {"arm": None, "scene_graph": None}
        self.silent = {"arm": False, "scene_graph": False}
        self.silent_s = silent_s
        self.events: list = []
        self._t_push = time.perf_counter()
        self.main_blocks = set(bundle.detectors[bundle.model].blocks)
        self.enrolment = enrolment
        self.score_all = score_all
        self.all_scores: dict = {name: [] for name in bundle.detectors}

    def _sensors(self, sens: dict, clip_s: float) -> None:
        """The sensor channel groups, then the motion inputs (the `effort` / `motion` blocks; no silence column of
        their own), each with a buffer of what a clip needs."""
        self.groups = parse_channels(sens["channels"])
        self.n_sensor = len(self.groups)
        self.groups += parse_channels(sens.get("motion_inputs", []))
        self.bins, self.max_gap = sens["bins"], sens["max_gap_s"]
        self.motion_points = sens.get("motion_points", 0)
        self.buffers = [_Buffer(clip_s + self.max_gap + 1.0) for _ in self.groups]
        self.chosen: list = [None] * len(self.groups)  # (topic, field) per group, fixed by the first message

    # ------------------------------------------------------------------------------------- inputs
    def select_topics(self, topics) -> None:
        """Fix each channel group's alternative as batch ingestion does: the first one among `topics`."""
        topics = set(topics)
        for g, alts in enumerate(self.groups):
            self.chosen[g] = next(((t, f) for t, f in alts if t in topics), None)

    def push_sensor(self, topic: str, t: float, fields) -> None:
        """A robot-state message (recording clock): `fields` maps field names to values (a dict or an object
        with attributes, e.g. a deserialised ROS message)."""
        get = fields.get if isinstance(fields, dict) else lambda k, d=None: getattr(fields, k, d)
        used = False
        for g, alts in enumerate(self.groups):
            pick = self.chosen[g]
            if pick is None:
                pick = next(((tp, f) for tp, f in alts if tp == topic and get(f) is not None), None)
                if pick is None:
                    continue
                self.chosen[g] = pick
            if pick[0] == topic:
                v = get(pick[1])
                if v is not None:
                    self.buffers[g].add(t, v)
                    used = True
        if used:
            self.last_seen["arm"] = float(t)

    def push_joint_state(self, t: float, position=None, effort=None, topic: str = "/franka_state_controller/joint_states",
                         velocity=None):
        fields = {k: v for k, v in (("position", position), ("effort", effort), ("velocity", velocity)) if v is not None}
        self.push_sensor(topic, t, fields)

    def push_scene_graph(self, t: float, triplets, subject: str = "person") -> None:
        """One scene-graph frame (video clock): (subject, predicate, object, score) triplets."""
        m = np.zeros((len(self.oi), len(self.pi)), np.float32)
        for s, p, o, score in triplets:
            if s == subject and o in self.oi and p in self.pi:
                m[self.oi[o], self.pi[p]] = max(m[self.oi[o], self.pi[p]], float(score))
        self.push_scene_graph_matrix(t, m)

    def push_scene_graph_matrix(self, t: float, m: np.ndarray) -> None:
        self.sg_t.append(float(t))
        self.sg_m.append(np.asarray(m, np.float32))
        self.sg_times.add(t, 0.0)
        self.last_seen["scene_graph"] = self.video_start_s + float(t)

    def push_frame(self, t: float, frame) -> list:
        """One video frame (video clock; RGB uint8 (H, W, 3) or a PyAV frame): the decisions and stream
        events it completes."""
        if not isinstance(frame, np.ndarray):
            frame = frame.to_ndarray(format="rgb24")
        self._t_push = time.perf_counter()
        out = self._watch(self.video_start_s + float(t))
        self.frame_times.add(t, 0.0)
        for start, frames in self.cutter.push(float(t), frame):
            out.append(self._decide(start, frames))
        return out

    def close(self) -> list:
        """The end of the stream: the clips its last frames complete (a padded final one if the bundle's
        `partial_clip` is pad)."""
        self._t_push = time.perf_counter()
        out = []
        for s, f in self.cutter.flush():
            out.append(self._decide(s, f, real=min(self.spec.length, self.cutter.k - s)))
        return out

    # ------------------------------------------------------------------------------------- decisions
    def _watch(self, now: float) -> list:
        """Events for streams that fell silent or came back (recording clock)."""
        out = []
        for name, last in self.last_seen.items():
            if last is None:
                continue
            gap = now - last
            if gap > self.silent_s and not self.silent[name]:
                self.silent[name] = True
                out.append({"type": "event", "event": "silent", "stream": name, "t": now - self.video_start_s,
                            "last_message_s": last - self.video_start_s,
                            "message": f"{name} silent for {gap:.1f} s"})
            elif gap <= self.silent_s and self.silent[name]:
                self.silent[name] = False
                out.append({"type": "event", "event": "resumed", "stream": name, "t": now - self.video_start_s,
                            "message": f"{name} back"})
        self.events += out
        return out

    def _blocks(self, start_s: float, end_s: float) -> dict:
        t0, t1 = self.video_start_s + start_s, self.video_start_s + end_s
        for b in self.buffers:
            b.trim(t0)
        while self.sg_t and self.sg_t[0] < start_s - self.sg_keep:
            self.sg_t.popleft()
            self.sg_m.popleft()
        have = {}
        streams = [b.stream(str(g)) for g, b in enumerate(self.buffers)]
        streams, motion = streams[:self.n_sensor], streams[self.n_sensor:]
        if motion and streams[0] is not None and all(s is not None for s in motion):
            for name, v in zip(GRID_BLOCKS, grid_blocks([streams[0], *motion], t0, t1, self.motion_points, self.max_gap)):
                if np.isfinite(v).all():
                    have[name] = v
        if all(s is not None for s in streams):
            v, ok = sensor_block(streams, t0, t1, self.bins, self.max_gap)
            if ok:
                have["sensor"] = v
        for g, st in enumerate(streams):  # each channel group on its own (the fused models' sensor blocks)
            if st is not None:
                v, ok = sensor_block([st], t0, t1, self.bins, self.max_gap)
                if ok:
                    have[sensor_group(g)] = v
                v, ok = dynamics_block([st], t0, t1)
                if ok:
                    have[dynamics_group(g)] = v
        if self.sg_t:
            from ..ingest.graphs import graph_block
            g, ok = graph_block(np.asarray(self.sg_t), np.stack(self.sg_m), start_s, end_s)
            if ok:
                have["scene_graph"] = g
        self.frame_times.trim(start_s)
        self.sg_times.trim(start_s)
        gaps = [self.frame_times.gap(start_s, end_s), *(b.gap(t0, t1) for b in self.buffers[:self.n_sensor]),
                self.sg_times.gap(start_s, end_s)]
        have["silence"] = np.asarray(gaps, np.float32)
        return have

    def _features(self, frames: list) -> tuple[np.ndarray, np.ndarray]:
        """(features, logits) of one clip: the batch pipeline's preprocessing and feature vector."""
        import torch

        from ..models.swin import features_and_logits
        x = self.pre(np.stack(frames))[None]
        if self._openvino is not None:
            feats, logits = self._openvino(x)
            return feats.numpy()[0], logits.numpy()
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bf16):
            feats, logits = features_and_logits(self.backbone, x)
        return feats.float().numpy()[0], logits.float().numpy()

    def _decide(self, start_tick: int, frames: list, real: int | None = None):
        fps = self.spec.fps
        start_s = start_tick / fps
        end_s = (start_tick + (real or self.spec.length)) / fps
        feats, logits = self._features(frames)
        filt = self.n_clips % self.phases
        self.beliefs[filt], surprise = self.bundle.grammar.step(self.beliefs.get(filt), logits)
        a = int(self.bundle.grammar.action_posterior(self.beliefs[filt]).argmax())
        action = self.classes[a]
        state = int(self.beliefs[filt].argmax())  # the script position (pipeline.extract.phase_blocks)
        if self.runs.get(filt, (None,))[0] != state:  # each filter's run, as `seconds_in_phase` counts it
            self.runs[filt] = (state, start_s)
        have = {"vision": feats, **self._blocks(start_s, end_s), "phase": np.array([state], np.float32),
                "context": np.array([end_s - self.runs[filt][1], surprise], np.float32)}
        if filt in self.previous:  # as pipeline.extract.sequence_block pairs them: one trained stride apart
            have[SEQUENCE] = np.concatenate([self.previous[filt], feats]).astype(np.float32)
        self.previous[filt] = np.asarray(feats, np.float32)
        det = self.bundle.detector_for(set(have))
        if det is None:  # e.g. a sensor-only bundle while the arm is silent
            self.n_clips += 1
            return {"type": "event", "event": "unscored", "t": end_s, "start_s": start_s, "end_s": end_s,
                    "message": f"clip {start_s:.2f}-{end_s:.2f} s unscored: no bundled detector for "
                               f"{'+'.join(sorted(have))}"}
        X = det.row(have)
        score, errors = self.evidence.score(det, X, end_s, self.n_clips)
        if self.score_all:
            for name, d in self.bundle.detectors.items():
                if d.can_score(have):
                    self.all_scores[name].append(
                        score if d is det else self.evidence.score(d, d.row(have), end_s, self.n_clips)[0])
        enrolled = self.enrolment is not None and det.name in self.enrolment.maps
        s_cal = float(self.enrolment.map(det.name, [score])[0]) if enrolled else score
        p = float(det.pvalue([s_cal], [a])[0])
        alarm = bool(self.windows.step(det.name, det.rule, p))
        shares, errors = det.evidence(X, errors)
        fired = max(shares, key=shares.get)
        missing = sorted(self.main_blocks - set(have))
        d = Decision(self.n_clips, start_s, end_s, score, p, alarm, det.name, missing, fired, shares, errors, action,
                     time.perf_counter() - self._t_push, det.rule.to_dict(), enrolled)
        self.n_clips += 1
        return d
