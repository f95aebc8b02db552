"""The bundle as an MLflow model (pyfunc flavour), logged "from code": MLflow stores this file and the
bundle folder as the model's artifacts; nothing is pickled, and loading verifies the bundle as `bundle.load`
does.

    import mlflow
    m = mlflow.pyfunc.load_model("models:/madri-all/1")
    m.predict(pd.DataFrame({"video": [...], "bag": [...], "scene_graph": [...]}))
    # -> one row per clip: recording, start_s, end_s, score, p_value, alarm, detector, missing, fired, action,
    #    enrolled, err_<modality> (its block's reconstruction error), share_<modality> (its share of the error)

Input columns: `video` (required), `bag`, `scene_graph` (paths or empty), `video_start_s` (optional:
else looked up in a manifest.csv above the video, else the bag's first stamp), `enrolment` (optional: an
operator's enrolment file for this bundle, `python -m madri_core enrol`). Each recording is replayed
through the monitor at the bundle's stride."""
from __future__ import annotations

from pathlib import Path

import mlflow
import pandas as pd

OUTPUT_COLUMNS = ["recording", "clip", "start_s", "end_s", "score", "p_value", "alarm", "detector", "missing", "fired",
                  "action", "enrolled"]


def predict_recordings(b, rows: pd.DataFrame) -> pd.DataFrame:
    from madri_core.live.enrol import load as load_enrolment
    from madri_core.live.monitor import Decision, Monitor
    from madri_core.live.replay import bag_messages, bag_topics, find_video_start, replay
    if "video" not in rows.columns:
        raise ValueError(f"input needs a `video` column (got {list(rows.columns)})")
    out = []
    for _, r in rows.iterrows():
        video = Path(r["video"])
        bag = Path(r["bag"]) if isinstance(r.get("bag"), str) and r.get("bag") else None
        sg = Path(r["scene_graph"]) if isinstance(r.get("scene_graph"), str) and r.get("scene_graph") else None
        start = r.get("video_start_s")
        if start is None or pd.isna(start):
            found = find_video_start(video)
            if found is not None:
                start = found[0]
            elif bag is not None:
                first = next(bag_messages(bag, bag_topics(bag), []), None)
                start = first[0] if first else 0.0
            else:
                start = 0.0
        enr = r.get("enrolment")
        enrolment = load_enrolment(enr, b) if isinstance(enr, str) and enr else None
        m = Monitor(b, video_start_s=float(start), enrolment=enrolment)
        res = replay(m, video, bag, sg)
        for d in res["outputs"]:
            if isinstance(d, Decision):
                row = {"recording": str(video), "clip": d.clip, "start_s": d.start_s, "end_s": d.end_s,
                       "score": d.score, "p_value": d.p_value, "alarm": d.alarm, "detector": d.detector,
                       "missing": ",".join(d.missing), "fired": d.fired, "action": d.action, "enrolled": d.enrolled}
                row.update({f"err_{k}": v for k, v in d.errors.items()})
                row.update({f"share_{k}": v for k, v in d.shares.items()})
                out.append(row)
    return pd.DataFrame(out, columns=None if out else OUTPUT_COLUMNS)


class BundleModel(mlflow.pyfunc.PythonModel):
    def load_context(self, context):
        from madri_core.live import bundle
        self.bundle = bundle.load(context.artifacts["bundle"])

    def predict(self, context, model_input: pd.DataFrame, params: dict | None = None) -> pd.DataFrame:
        return predict_recordings(self.bundle, pd.DataFrame(model_input))


def log_and_register(bundle_dir: Path, registered_name: str) -> str:
    """Log the bundle as a pyfunc model in a new MLflow run and register it; returns models:/name/version."""
    from madri_core import tracking
    from madri_core.live.bundle import verify as verify_bundle
    meta = verify_bundle(bundle_dir)
    with tracking.run(name=f"export {meta['model']}"):
        tracking.log_params({"bundle_model": meta["model"], "bundle_stride": meta["preprocess"]["stride"],
                             "bundle_format": meta["format"]})
        info = mlflow.pyfunc.log_model(name="bundle", python_model=str(Path(__file__).resolve()),
                                       artifacts={"bundle": str(Path(bundle_dir).resolve())},
                                       registered_model_name=registered_name, pip_requirements=[])
        for name, d in meta["detectors"].items():
            c = d["calibration"]
            tracking.log_metrics({f"{name.replace('+', '-')}/calibration_per_min": c["calibration_per_min"],
                                  f"{name.replace('+', '-')}/calibration_upper95_per_min": c["calibration_upper95_per_min"]})
    version = info.registered_model_version
    return f"models:/{registered_name}/{version}" if version else info.model_uri


mlflow.models.set_model(BundleModel())
