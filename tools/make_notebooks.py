"""Write the notebooks' source (outputs stripped) from the cells below: `python tools/make_notebooks.py`.
Edit here or in JupyterLab; either way commit them without outputs."""
from pathlib import Path

import nbformat as nbf

KERNEL = {"display_name": "MADRI (.venv)", "language": "python", "name": "madri"}


def notebook(cells):
    nb = nbf.v4.new_notebook()
    nb.metadata["kernelspec"] = KERNEL
    nb.metadata["language_info"] = {"name": "python"}
    for i, (kind, src, *tags) in enumerate(cells):
        c = nbf.v4.new_markdown_cell(src) if kind == "md" else nbf.v4.new_code_cell(src)
        c.id = f"cell-{i:02d}"  # stable ids: regenerating changes nothing
        if tags:
            c.metadata["tags"] = tags
        nb.cells.append(c)
    return nb


NB00 = [
    ("md", "# 00 · The simulated handover dataset\n\n"
           "**Input:** a dataset folder in the manifest layout (`python -m madri_core simulate`).  \n"
           "**Output:** this report: episodes per participant, a frame of each action, frames around each "
           "failure, torque traces with the onset marked, one clip's scene graph (clean against noisy)."),
    ("code", "from pathlib import Path\n\nfrom madri_core import overview"),
    ("code", "data_dir = \"../data/sim_default_seed0\"  # dataset folder holding manifest.csv\n"
             "graph_episode = \"\"  # episode whose scene graph is shown; empty: the first failure\n"
             "graph_clip = 2  # which 32-frame clip of it", "parameters"),
    ("code", "root = Path(data_dir).resolve()\nmanifest = overview.load_manifest(root)\n"
             "graph_episode = graph_episode or manifest.loc[manifest.anomaly_type != '', 'episode'].iloc[0]\n"
             "overview.summary(root)"),
    ("md", "## The seven actions\nOne frame from the middle of each action in a normal episode."),
    ("code", "overview.action_frames(root);"),
    ("md", "## The failures\nEach row: one failure kind, frames one second before its onset to two after."),
    ("code", "overview.anomaly_frames(root);"),
    ("md", "## Joint torques and fingers from the ROS bags\nMeasured torques (`effort` of "
           "`/franka_state_controller/joint_states`) and finger positions, the onset in red. The torques are "
           "PyBullet's motor torques: gravity, the cup's load, contacts."),
    ("code", "overview.torque_traces(root);"),
    ("md", "## One clip's scene graph\nThe person's relations over one 32-frame clip, the highest score of each "
           "(object, predicate): the simulator's truth against the noisy generator's output."),
    ("code", "fig, mats = overview.scene_graph_clip(root, graph_episode, 32 * graph_clip)"),
    ("code", "# recorded for tests and later notebooks\n"
             "recorded = {'episodes': len(manifest), 'failures': int((manifest.anomaly_type != '').sum()),\n"
             "            'graph_relations_clean': int((mats['scene_graph_clean'] > 0).sum()),\n"
             "            'graph_relations_noisy': int((mats['scene_graph'] > 0).sum())}\nrecorded"),
]


PARAMS_CELL = ('params_file = "default.yaml"  # parameter set in params/ (or a path)\n'
               'run_id = ""  # MLflow run to log into (the sweep creates one); empty: a new run\n'
               'overrides = {}  # any key of params/base.yaml, e.g. {"data_dir": "/path/to/recordings"}')
SETUP = ("p = params.with_overrides(params.load(params_file), overrides)\n"
         "run = tracking.run(run_id, name={name!r} + ' ' + p['name'])\nrun.__enter__()\n"
         "tracking.log_params(p)\n{{k: p[k] for k in {keys!r}}}")
END = "import mlflow\nmlflow.end_run()"

NB01 = [
    ("md", "# 01 · Fine-tune action recognition (Swin3D)\n\n"
           "**Input:** a dataset in the manifest layout, a parameter set (`params/`).  \n"
           "**Output:** `results/<name>/finetune/best.pt` (weights + classes, clip length, frame rate, "
           "preprocessing, configuration, MLflow run id) and `last.pt` (resumable), `grammar.json` (the task's "
           "script, for decoding), the confusion matrices and action timelines, per-epoch loss / accuracy / "
           "macro-F1 in MLflow.\n\n"
           "Train and validation clips come from different participants (`train_participants`, "
           "`val_participants`); the test participants are only scored at the end. Re-running resumes from "
           "`last.pt` when the configuration is unchanged."),
    ("code", "from madri_core import params, stages, tracking"),
    ("code", PARAMS_CELL, "parameters"),
    ("code", SETUP.format(name="finetune", keys=["backbone", "embed_dim", "depths", "frames_kept", "crop", "ft_epochs",
                                                  "ft_lr", "train_participants", "val_participants"])),
    ("code", "result = stages.finetune(p)\nresult['weights_source']"),
    ("md", "## Training curves"),
    ("code", "result['history'].plot(subplots=True, figsize=(8, 6), marker='o');"),
    ("md", "## Confusion matrices of the best epoch (like the paper's Fig. 3)"),
    ("code", "result['figure']"),
    ("md", "## Decoding with the task's script\n"
           "Within one 2-second clip, placing the cup and picking it up again are the same scene in opposite "
           "orders, and so are the two handovers; where the clip sits in the episode tells them apart. "
           "`madri_core/grammar.py` learns the script from the training participants' clip labels (states: an "
           "action and how many stretches of it came before) and decodes each episode's classifier scores: "
           "**online** calls each clip from it and the clips before it (what a robot can use live), **offline** "
           "takes the most likely path of the whole episode (Viterbi). *Single clip* is the network alone, *script "
           "alone* the likeliest action at each clip's place in the episode without looking at the video (how much "
           "the order alone gives away); the features for anomaly detection are the same either way."),
    ("code", "result['decoding'].pivot(index='decoding', columns='split', values='macro_f1')"
             ".loc[['single clip', 'online', 'offline', 'script alone (no video)']].round(3)"),
    ("code", "result['timelines']"),
    ("code", "# recorded for tests and for the comparison\n"
             "recorded = {k: result[k] for k in ('epochs', 'best_epoch', 'val_macro_f1', 'val_accuracy', "
             "'test_macro_f1', 'test_accuracy', 'val_macro_f1_online', 'test_macro_f1_online', "
             "'val_macro_f1_offline', 'test_macro_f1_offline', 'train_clips', 'val_clips', 'test_clips', "
             "'weights_source')}\n"
             "recorded"),
    ("code", END),
]

NB02 = [
    ("md", "# 02 · Extract features (Swin3D, head removed)\n\n"
           "**Input:** `results/<name>/finetune/best.pt`, the dataset.  \n"
           "**Output:** one `feature_dim`-long vector per clip (the last stage's global average) in "
           "`results/cache/features/<key>.npz`, reused while the checkpoint, the preprocessing, the clip table "
           "and the feature definition are unchanged. With `extract_mode: auto` "
           "fp32 and bf16 autocast are timed on the device and the fastest that matches fp32 is kept. "
           "`torchrun --nproc-per-node N -m madri_core extract --params ...` shards the same work by recording."),
    ("code", "from madri_core import params, stages, tracking"),
    ("code", PARAMS_CELL, "parameters"),
    ("code", SETUP.format(name="extract", keys=["extract_mode", "extract_batch", "frames_kept", "crop"])),
    ("code", "result = stages.extract(p)\n{k: v for k, v in result.items() if k != 'mode_timings'}"),
    ("code", "result['mode_timings']"),
    ("code", "recorded = {k: result[k] for k in ('mode', 'clips', 'dim', 'reused', 's_per_clip_total')}\nrecorded"),
    ("code", END),
]

NB03 = [
    ("md", "# 03 · Train a feature autoencoder (or a reference detector)\n\n"
           "**Input:** the clip table and the features of notebook 02; `model` names the modalities "
           "(`vision`, `vision+sensor`, `vision+scene_graph`, `vision+scene_graph_clean`, `all`, `sensor`, "
           "`scene_graph`) or a reference detector on the `all` features (`iforest`, `ocsvm`, `pca`).  \n"
           "**Output:** `results/<name>/models/<model>/`: `detector.joblib`, `scores.parquet` (val and test "
           "clips, the error split by modality), `metrics.csv`; metrics in MLflow.\n\n"
           "Architecture and training come from the parameter set (`ae_single_*` for one modality, "
           "`ae_multi_*` for several, `ae_epochs`, `ae_dropout`, ...); change them with `overrides`. The "
           "detector trains on normal videos of the training participants only."),
    ("code", "from madri_core import params, stages, tracking"),
    ("code", 'model = "all"  # modalities joined by +, or iforest / ocsvm / pca\n' + PARAMS_CELL, "parameters"),
    ("code", SETUP.format(name="autoencoder", keys=["ae_single_layers", "ae_single_bottleneck", "ae_multi_enc_layers",
                                                     "ae_multi_dec_layers", "ae_multi_bottleneck", "ae_epochs"])
             + "\nimport mlflow\nmlflow.set_tag('model', model)"),
    ("code", "result = stages.train_detector(p, model)"),
    ("md", "## Metrics on the held-out participants\n`paper`: clips of anomalous test videos only (the paper's "
           "set); `full`: every test video. `f1_paper` is the paper's per-video min-max threshold sweep — an "
           "**offline oracle** (it sees the labels and each whole video); `f1_deploy` uses the 95th percentile "
           "of normal validation errors, applied clip by clip."),
    ("code", "result['metrics'][['eval_set', 'kind', 'auroc', 'auroc_lo', 'auroc_hi', 'aupr', 'f1_paper', 'f1_deploy', "
             "'delay_s', 'false_alarms_per_min']].round(3)"),
    ("code", "recorded = {'model': model, 'auroc_paper': result['auroc_paper'], 'auroc_full': result['auroc_full'], "
             "'threshold': result['threshold']}\nrecorded"),
    ("code", END),
]

NB04 = [
    ("md", "# 04 · Full-video reconstruction baseline\n\n"
           "**Input:** the dataset's videos as grayscale clips (`pixel_frames` x `pixel_size`^2).  \n"
           "**Output:** `results/<name>/models/pixel_baseline/` like notebook 03; a grid of input and "
           "reconstructed frames in MLflow. Scored with the same protocols as the feature models."),
    ("code", "from madri_core import params, stages, tracking"),
    ("code", PARAMS_CELL, "parameters"),
    ("code", SETUP.format(name="pixel", keys=["pixel_frames", "pixel_size", "pixel_channels", "pixel_epochs"])),
    ("code", "result = stages.pixel_baseline(p)"),
    ("md", "## Input (top) and reconstruction (bottom) of an anomalous test clip"),
    ("code", "result['figure']"),
    ("code", "result['metrics'][['eval_set', 'kind', 'auroc', 'auroc_lo', 'auroc_hi', 'f1_paper', 'f1_deploy']].round(3)"),
    ("code", "recorded = {'auroc_paper': result['auroc_paper'], 'auroc_full': result['auroc_full'], "
             "'epochs': result['epochs']}\nrecorded"),
    ("code", END),
]

NB05 = [
    ("md", "# 05 · Compare the models\n\n"
           "**Input:** `results/<name>/models/*/scores.parquet` of notebooks 03 and 04.  \n"
           "**Output:** `results/<name>/metrics.csv` (one row per model x evaluation set x anomaly kind), "
           "`roc.png`, `error_traces.png`, `kde.png`.\n\n"
           "`paper`: clips of anomalous test videos (the paper's evaluation set); `full`: every test video. "
           "AUROC intervals: 95 % bootstrap over test videos. `f1_paper` is an offline oracle (per-video min-max, "
           "best threshold with the labels); `f1_deploy` thresholds at the 95th percentile of normal validation "
           "errors."),
    ("code", "from madri_core import params, report, stages, tracking"),
    ("code", PARAMS_CELL, "parameters"),
    ("code", SETUP.format(name="compare", keys=["models", "test_participants"])),
    ("code", "result = stages.compare(p)\nprint('missing models:', result['missing'] or 'none')\n"
             "print(report.format_table(result['summary']))"),
    ("md", "## ROC of every model (like the paper's Fig. 7)"),
    ("code", "result['figures']['roc.png']"),
    ("md", "## Reconstruction error over time, one test video per anomaly kind (like Figs. 5-6)\nThe red line is "
           "the anomaly's onset."),
    ("code", "result['figures']['error_traces.png']"),
    ("md", "## Normal against anomalous errors"),
    ("code", "result['figures']['kde.png']"),
    ("md", "## Per anomaly kind (AUROC on the paper's set)"),
    ("code", "m = result['metrics']\n"
             "m[(m.eval_set == 'paper')].pivot_table(index='model', columns='kind', values='auroc').round(2)"),
    ("code", "recorded = {r.model + '/' + r.eval_set: round(float(r.auroc), 4) for r in result['summary'].itertuples()}\n"
             "recorded"),
    ("code", END),
]

NOTEBOOKS = {"00_simulated_dataset.ipynb": NB00, "01_finetune_action_recognition.ipynb": NB01,
             "02_extract_features.ipynb": NB02, "03_train_autoencoder.ipynb": NB03,
             "04_video_reconstruction_baseline.ipynb": NB04, "05_compare_models.ipynb": NB05}

if __name__ == "__main__":
    out = Path(__file__).resolve().parent.parent / "notebooks"
    for name, cells in NOTEBOOKS.items():
        nbf.write(notebook(cells), out / name)
