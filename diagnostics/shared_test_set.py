"""A test set two data sets can both be scored on: the test videos of one that no other trained on.

Two simulated sets made with the same seed share scenes (video names): the 200-video quickstart's first
videos are the 80-video one's at twice the length, but the splits differ, so each one's test split holds
videos the other trained on. Models trained on either are compared fairly only on videos neither saw.
This writes a data set of links to the test videos of ``--data`` whose names are in no other set's train
or val split (``--exclude``), with its own manifest, for `opa evaluate` with several checkpoints:

    python diagnostics/shared_test_set.py --data QS200/data --exclude QS80/data --out CMP/data
    opa evaluate CMP/data --checkpoint QS200/runs/opa --prefer last \\
        --baselines copy-last,qs80=QS80/runs/opa/checkpoints/last.ckpt

(QS200, QS80: two `opa quickstart --out` folders, e.g. 200 and 80 videos from one seed.)
"""
from __future__ import annotations

import argparse
import os
import shutil
from pathlib import Path

from opa.data import store
from opa.io import read_json


def trained_on(root: Path) -> set[str]:
    st = store.Store(root)
    return {r.name for split in ("train", "val") for r in st.videos(split)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, type=Path, help="the set whose test videos are kept")
    ap.add_argument("--exclude", nargs="+", required=True, type=Path,
                    help="sets whose train and val videos are left out")
    ap.add_argument("--out", required=True, type=Path, help="a new folder (links to --data's videos)")
    args = ap.parse_args()
    if args.out.exists():
        raise SystemExit(f"{args.out} exists: give a new folder")
    seen = set().union(*(trained_on(r) for r in args.exclude))
    tests = [r.name for r in store.Store(args.data).videos("test")]
    keep = [name for name in tests if name not in seen]
    if not keep:
        raise SystemExit(f"{args.data}: every test video is in a train or val split of {args.exclude}")
    for name in keep:
        link = store.video_dir(args.out, name)
        link.parent.mkdir(parents=True, exist_ok=True)
        os.symlink(os.path.relpath(store.video_dir(args.data, name).resolve(), link.parent), link,
                   target_is_directory=True)
    if (args.data / "simulate.yaml").is_file():
        shutil.copy(args.data / "simulate.yaml", args.out / "simulate.yaml")
    manifest = read_json(args.data / "manifest.json")
    store.write_manifest(args.out, producer=manifest.get("producer"), frame_size=manifest.get("frame_size"))
    print(f"{args.out}: {len(keep)} of {args.data}'s {len(tests)} test videos (the others are in a train or val split "
          f"of {', '.join(map(str, args.exclude))})")


if __name__ == "__main__":
    main()
