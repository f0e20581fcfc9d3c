"""Command line for :func:`models.rh_calibration.calibrate` on a store's training split."""
from __future__ import annotations

import argparse
import json

import numpy as np

from models.rh_calibration import calibrate
from models.rh_predictor import RHPredictor
from mpf_train.data.datamodule import SampleDataset
from mpf_train.data.store import Store


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--store", required=True)
    ap.add_argument("--split", default="train", choices=["train"], help="calibrate on training data only")
    ap.add_argument("--samples", type=int, default=4096)
    ap.add_argument("--importance", action="store_true", help="fit the importance weight too")
    ap.add_argument("--scales", action="store_true", help="fit the rule scales too")
    ap.add_argument("--hierarchy", default=None, help="rules YAML (default: the code default)")
    args = ap.parse_args(argv)
    ds = SampleDataset(Store.open(args.store).split(args.split))
    batch = ds.__getitems__(np.linspace(0, len(ds) - 1, min(args.samples, len(ds))).astype(int))
    model = RHPredictor(hierarchy=args.hierarchy)
    print(json.dumps(calibrate(model, batch, importance=args.importance, scales=args.scales)))


if __name__ == "__main__":
    main()
