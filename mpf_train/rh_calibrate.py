"""Command line for :func:`models.rh_calibration.calibrate` on a store's training split."""
from __future__ import annotations

import argparse
import datetime
import json
from pathlib import Path

import numpy as np

from models.rh_calibration import calibrate, fit_density_sigma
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
    ap.add_argument("--density-sigma", action="store_true",
                    help="fit only the spread of the RH density (density_sigma) by maximum likelihood")
    ap.add_argument("--steps", type=int, default=1, help="with --density-sigma: future steps in the likelihood")
    ap.add_argument("--out", default=None, help="also write the fit, with its command and data, to this JSON file")
    args = ap.parse_args(argv)
    ds = SampleDataset(Store.open(args.store).split(args.split))
    batch = ds.__getitems__(np.linspace(0, len(ds) - 1, min(args.samples, len(ds))).astype(int))
    model = RHPredictor(hierarchy=args.hierarchy)
    if args.density_sigma:
        fit = fit_density_sigma(model, batch, steps=args.steps)
    else:
        fit = calibrate(model, batch, importance=args.importance, scales=args.scales)
    print(json.dumps(fit))
    if args.out:
        record = {"fit": fit, "store": str(Path(args.store).name), "split": args.split, "samples": len(batch),
                  "argv": argv if argv is not None else __import__("sys").argv[1:],
                  "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}
        from mpf_train.atomic import write_text_atomic

        write_text_atomic(json.dumps(record, indent=2) + "\n", args.out)


if __name__ == "__main__":
    main()
