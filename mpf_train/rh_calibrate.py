"""Command line for :func:`models.rh_calibration.calibrate` (and ``fit_density_sigma``) on a
store's training split.

Every run writes a record of what it fitted to a JSON file: the fitted values, the loss before
and after, the data (store, split, samples), the predictor's settings, the date and the command
line; by default ``rh_calibration.json`` in a fresh run folder ``logs/rh_calibrate/<date>``
(``--out`` to choose the file). The shipped defaults in ``configs/predictor/rh.yaml`` cite such a
record, copied to ``docs/calibration/``.

    python -m mpf_train.rh_calibrate --store data/store/cologne8-XXXX --importance \\
        --set num_lane_hypotheses=2 --out docs/calibration/rh_boltzmann.json
    python -m mpf_train.rh_calibrate --store data/store/cologne8-XXXX --prior --objective metrics \\
        --beta 3 --num-samples 20 --out docs/calibration/rh_branch_prior.json
    python -m mpf_train.rh_calibrate --store data/store/cologne8-XXXX --density-sigma --steps 8 \\
        --out docs/calibration/rh_density_sigma.json

Each record also holds the values before the fit (``start``: the fit is local) and the tree it
was made with (``model``).
"""
from __future__ import annotations

import argparse
import datetime
import json
import shlex
import sys
from pathlib import Path

import numpy as np
import yaml

from models.rh_calibration import calibrate, fit_density_sigma
from models.rh_predictor import RHPredictor
from mpf_train.data.datamodule import SampleDataset
from mpf_train.data.store import Store


def _settings(pairs: list[str]) -> dict:
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise SystemExit(f"--set expects key=value (a flat RHPredictor setting, RHPredictor.from_flat), got {pair!r}")
        out[key] = yaml.safe_load(value)
    return out


def _state(model: RHPredictor) -> dict:
    """The values a calibration can move, as they are now."""
    out = {"temperature": model.zeta.item(), "importance_weight": model.importance_weight.item(),
           "density_sigma": model.density_sigma.item(), "density_sigma_rate": model.density_sigma_rate.item()}
    bp = model.branch_prior
    out["branch_prior"] = "tree" if bp is None else bp.weights()
    return out


def _model_settings(model: RHPredictor) -> dict:
    """The tree and route settings the fit was made with (the records must name the tree)."""
    t = model.tree
    return {"num_lane_hypotheses": model.num_lane_hypotheses, "num_stages": t.num_stages,
            "max_children": list(t.max_children), "lane_accels": sorted(set(t.lane_accel.tolist())),
            "lane_changes": sorted(set(t.lane_change.tolist())), "branch_prior": "tree" if model.branch_prior is None else "fitted",
            "rules": model.hierarchy.names}


def _write_record(record: dict, out: str | None, now) -> Path:
    path = Path(out) if out else Path("logs/rh_calibrate") / now.strftime("%Y-%m-%d_%H-%M-%S") / "rh_calibration.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    from mpf_train.atomic import write_text_atomic

    write_text_atomic(json.dumps(record, indent=2) + "\n", path)
    print(f"record: {path}")
    return path


def _cv_record(args, argv_list: list[str], settings: dict, batch) -> dict:
    """``--cv-density``: :func:`models.rh_calibration.fit_constant_velocity_density` and its record."""
    from models.constant_velocity import ConstantVelocity
    from models.rh_calibration import fit_constant_velocity_density

    model = ConstantVelocity(**settings)
    start = {"density_std": model.density_std, "density_std_rate": model.density_std_rate}
    fit = fit_constant_velocity_density(model, batch, steps=args.steps, max_iter=args.max_iter)
    print(json.dumps(fit))
    now = datetime.datetime.now(datetime.timezone.utc)
    record = {"fit": fit, "loss": {"name": "mean log-likelihood of the observed positions (higher is better)",
                                   "before": fit["log_lik_before"], "after": fit["log_lik_after"]},
              "fitted": ["density_std"] + (["density_std_rate"] if args.steps > 1 else []),
              "predictor": "models.constant_velocity.ConstantVelocity",
              "store": Path(args.store).name, "split": args.split, "samples": len(batch), "settings": settings,
              "start": start, "argv": argv_list,
              "command": "python -m mpf_train.rh_calibrate " + " ".join(shlex.quote(a) for a in argv_list),
              "date": now.isoformat(timespec="seconds")}
    _write_record(record, args.out, now)
    return record


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--store", required=True)
    ap.add_argument("--split", default="train", choices=["train"], help="calibrate on training data only")
    ap.add_argument("--samples", type=int, default=4096)
    ap.add_argument("--importance", action="store_true", help="fit the prior share (importance_weight) too")
    ap.add_argument("--scales", action="store_true", help="fit the rule scales too")
    ap.add_argument("--prior", action="store_true", help="fit the branch prior's weights too (models.branch_prior)")
    ap.add_argument("--objective", default="nll", choices=["nll", "metrics"],
                    help="nll: likelihood of the closest branch; metrics: expected ADE + beta x expected minADE")
    ap.add_argument("--beta", type=float, default=3.0, help="with --objective metrics: weight of the expected minADE")
    ap.add_argument("--num-samples", type=int, default=20, help="with --objective metrics: N of the minADE")
    ap.add_argument("--temperature-init", type=float, default=None,
                    help="the temperature the fit starts from (default: the settings' or the code default)")
    ap.add_argument("--prior-init", default="zeros", choices=["zeros", "shipped"],
                    help="with --prior: start from a zero prior (default; I = 0.5 everywhere) or the shipped weights")
    ap.add_argument("--hierarchy", default=None, help="rules YAML (default: the code default)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a setting of the calibrated model under its flat name (RHPredictor.from_flat; repeatable), "
                         "e.g. num_lane_hypotheses=2")
    ap.add_argument("--density-sigma", action="store_true",
                    help="fit only the spread of the RH density (density_sigma) by maximum likelihood")
    ap.add_argument("--cv-density", action="store_true",
                    help="fit the constant-velocity predictor's density spread (density_std, density_std_rate) instead")
    ap.add_argument("--steps", type=int, default=1, help="with --density-sigma / --cv-density: future steps in the likelihood")
    ap.add_argument("--max-iter", type=int, default=100, help="L-BFGS iterations")
    ap.add_argument("--out", default=None,
                    help="the record's JSON file (default: logs/rh_calibrate/<date>/rh_calibration.json)")
    args = ap.parse_args(argv)
    argv_list = list(argv) if argv is not None else sys.argv[1:]
    settings = _settings(args.set)
    if args.objective == "metrics" and (args.beta < 0 or args.num_samples < 1):
        raise SystemExit(f"--beta must be >= 0 and --num-samples >= 1, got {args.beta}, {args.num_samples}")
    init = dict(settings)  # the model the fit starts from: the settings, a zero prior, a start temperature
    if args.prior and args.prior_init == "zeros":
        init.setdefault("branch_prior", {})  # the fit does not start from its own earlier result
    if args.temperature_init is not None:
        init["temperature"] = args.temperature_init
    ds = SampleDataset(Store.open(args.store).split(args.split))
    batch = ds.__getitems__(np.linspace(0, len(ds) - 1, min(args.samples, len(ds))).astype(int))
    if args.cv_density:
        return _cv_record(args, argv_list, settings, batch)
    model = RHPredictor.from_flat(hierarchy=args.hierarchy, **init)
    start = _state(model)
    if args.density_sigma:
        fit = fit_density_sigma(model, batch, steps=args.steps)
    else:
        fit = calibrate(model, batch, importance=args.importance, scales=args.scales, prior=args.prior,
                        objective=args.objective, beta=args.beta, num_samples=args.num_samples, max_iter=args.max_iter)
    print(json.dumps(fit))
    now = datetime.datetime.now(datetime.timezone.utc)
    record = {
        "fit": fit,
        "loss": ({"name": "mean log-likelihood of the observed positions (higher is better)",
                  "before": fit["log_lik_before"], "after": fit["log_lik_after"]} if args.density_sigma else
                 {"name": ("mean NLL of the closest valid branch under the Boltzmann distribution"
                           if args.objective == "nll" else
                           f"expected mean ADE + {args.beta} x expected minADE of {args.num_samples} samples (m)"),
                  "before": fit["loss_before"], "after": fit["loss_after"]}),
        "fitted": (["density_sigma"] + (["density_sigma_rate"] if args.steps > 1 else [])) if args.density_sigma else
                  (["temperature"] + (["importance_weight"] if args.importance else [])
                   + ([f"scale_{r.name}" for r in model.hierarchy.rules] if args.scales else [])
                   + (["branch_prior"] if args.prior else [])),
        "store": Path(args.store).name, "split": args.split, "samples": len(batch),
        "settings": settings, "hierarchy": args.hierarchy or "rules.hierarchy.DEFAULT_RULES",
        "start": start,  # the calibrated values before the fit (the fit is local: it depends on them)
        "model": _model_settings(model),
        "argv": argv_list,
        "command": "python -m mpf_train.rh_calibrate " + " ".join(shlex.quote(a) for a in argv_list),
        "date": now.isoformat(timespec="seconds"),
    }
    _write_record(record, args.out, now)
    return record


if __name__ == "__main__":
    main()
