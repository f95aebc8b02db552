"""What the notebooks call, one module per stage: each loads its inputs from the previous stages'
outputs (paths.py), does its work, logs through tracking.py and returns a small typed result.

    finetune  notebook 01   the backbone, the task's script, confusion and timelines
    extract   notebook 02   features of every clip into the feature cache
    detect    notebook 03   one feature detector (or reference detector) per model name
    pixel     notebook 04   the full-video baseline
    compare   notebook 05   every model's scores: metrics.csv, figures, the table
"""
