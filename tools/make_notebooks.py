"""Write the notebooks' source (outputs stripped) from the cells below: `python tools/make_notebooks.py`.
Edit here or in JupyterLab; either way commit them without outputs."""
from pathlib import Path

import nbformat as nbf

KERNEL = {"display_name": "MADRI (.venv)", "language": "python", "name": "madri"}


def notebook(cells):
    nb = nbf.v4.new_notebook()
    nb.metadata["kernelspec"] = KERNEL
    nb.metadata["language_info"] = {"name": "python"}
    for kind, src, *tags in cells:
        c = nbf.v4.new_markdown_cell(src) if kind == "md" else nbf.v4.new_code_cell(src)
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

if __name__ == "__main__":
    out = Path(__file__).resolve().parent.parent / "notebooks"
    nbf.write(notebook(NB00), out / "00_simulated_dataset.ipynb")
