"""Whether bundles exported by earlier code still load: each bundle folder under the given folders loaded by this
checkout's `live.bundle.load`, one line each (its model, when it was exported, and what it loaded as or why it is
refused). Exit code 1 when one fails with anything other than a clear BundleError.

    python tools/load_bundles.py results/default/bundles
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main() -> int:
    from madri_core.live import bundle as B
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", type=Path)
    a = ap.parse_args()
    status = 0
    for folder in a.folders:
        for manifest in sorted(folder.glob(f"*/{B.MANIFEST}")):
            meta = json.loads(manifest.read_text())
            head = f"{manifest.parent.name}: {meta.get('model')} exported {meta.get('created')}"
            try:
                b = B.load(manifest.parent)
            except B.BundleError as e:
                print(f"{head} -> refused: {e}")
                continue
            except Exception as e:  # anything else is a defect of the loader
                print(f"{head} -> FAILED: {type(e).__name__}: {e}")
                status = 1
                continue
            kinds = ", ".join(f"{name}: {type(d.detector).__name__}, rule {d.rule}" for name, d in b.detectors.items())
            print(f"{head} -> loads ({kinds})")
    return status


if __name__ == "__main__":
    sys.exit(main())
