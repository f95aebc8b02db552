"""A second client of the test tracking server, run beside the smoke sweep: `python tests/mlflow_writer.py
EXPERIMENT N` logs N runs (a parameter, a metric history, a small artifact each) to MLFLOW_TRACKING_URI and
prints their ids as JSON on its last line."""
import json
import sys
import tempfile
from pathlib import Path

import mlflow

experiment, n = sys.argv[1], int(sys.argv[2])
mlflow.set_experiment(experiment)
ids = []
with tempfile.TemporaryDirectory() as tmp:
    for i in range(n):
        with mlflow.start_run(run_name=f"writer {i}") as run:
            mlflow.log_param("i", i)
            for step in range(5):
                mlflow.log_metric("value", i + step / 10, step=step)
            note = Path(tmp) / "note.txt"
            note.write_text(f"run {i}\n")
            mlflow.log_artifact(str(note))
            ids.append(run.info.run_id)
print(json.dumps(ids))
