"""Writes experiments/tuning.toml: a small grid per method of experiments/methods.toml, at its
settings (H = 1, u = 5), chosen on validation frames only.

    python experiments/make_tuning.py
    fedcdl table experiments/tuning.toml --scale small --seeds 0,1           # run the grid
    fedcdl table experiments/tuning.toml --scale small --seeds 0,1 --tune    # choose, write back
"""
from pathlib import Path

import tomli_w

from fedcdl.launch.tables import load_table

GRIDS = {  # row of methods.toml -> the settings each grid point sets (one key varied, or a pair)
    "dronet": [{"lr": v} for v in (3e-4, 1e-3, 3e-3)]  # Adam (the paper's), then SGD with momentum
    + [{"optimizer": "sgd", "momentum": 0.9, "lr": v} for v in (0.003, 0.01, 0.03)],
    "fedprox": [{"fedprox_mu": v} for v in (0.001, 0.01, 0.1)],
    "moon-dfl": [{"moon_mu": v} for v in (0.01, 0.03, 0.1, 1.0, 5.0)]  # 0.1 was the lowest first: it won
    + [{"moon_mu": 0.03, "moon_tau": v} for v in (0.1, 1.0)],  # tau around its default 0.5, at the chosen mu
    "cdl": [{"cdl_lambda": v} for v in (0.5, 2.0, 8.0)]  # beta 0.5 constant: then beta at the chosen lambda
    + [{"cdl_lambda": 2.0, "beta": v} for v in (0.1, 0.9)]
    + [{"label": "beta0.9to0.1", "cdl_lambda": 2.0, "beta_schedule": "linear", "beta": 0.9, "beta_final": 0.1}],
    # plain SGD (the analysed setting), then heavy-ball momentum 0.9 (how they are usually run;
    # its effective step is 10x, so its grid sits lower)
    "scaffold": [{"optimizer": "sgd", "lr": v} for v in (0.01, 0.03, 0.1)]
    + [{"optimizer": "sgd", "momentum": 0.9, "lr": v} for v in (0.003, 0.01, 0.03)],
    "tracking": [{"optimizer": "sgd", "lr": v} for v in (0.01, 0.03, 0.1)]
    + [{"optimizer": "sgd", "momentum": 0.9, "lr": v} for v in (0.003, 0.01, 0.03)],
    "fedadam": [{"method.fedadam.server_lr": v} for v in (0.001, 0.01, 0.1)],
    "ditto": [{"method.ditto.lam": v} for v in (0.01, 0.1, 1.0)],
}  # FedAvg and FedBN have no setting of their own
CRITERIA = {"ditto": "own"}  # Ditto's lambda acts on the personal models: scored by each silo's own model
here = Path(__file__).parent
methods = load_table(here / "methods.toml")
rows = {r.name: r for r in methods.rows}
text = Path(here / "methods.toml").read_text()
scales = text[text.index("[scale.smoke]"):text.index("[[row]]")]
out = ['''# The tuning grid of experiments/methods.toml: for each method a small grid of its own
# hyperparameters, at that file's settings (Gaia, H = 1, u = 5), chosen on validation frames only
# (the fleet model on each silo's validation frames, mean over silos; for a personalised method,
# criterion = "own", each silo's own model on its own validation frames), never on test frames.
# Written by experiments/make_tuning.py: edit the grids there.
#
#   fedcdl table experiments/tuning.toml --scale small --seeds 0,1
#   fedcdl table experiments/tuning.toml --scale small --seeds 0,1 --tune   # writes the choice into methods.toml

[table]
name = "tuning"
title = "Tuning grid of the methods table (Gaia, H = 1, u = 5), chosen on validation frames"
tunes = "experiments/methods.toml"
''' + "".join(f"{k} = {tomli_w.dumps({k: v}).split('=', 1)[1].strip()}\n" for k, v in methods.settings.items())
       + 'published = { scale = "small", seeds = [0, 1] }\n', scales]
for name, points in GRIDS.items():
    base = rows[name]
    varied = {k for p in points for k in p if k != "label"}  # the grid's keys: a point sets its own, else the default
    for point in points:
        point = dict(point)  # a "label" names a point whose keys would make too long a run id
        label = point.pop("label", None) or "-".join(f"{k.rsplit('.', 1)[-1]}{v}" for k, v in point.items()
                                                    if k != "optimizer")
        settings = {**{k: v for k, v in base.settings.items() if k not in varied}, **point}
        # the method's bare name: what a point sets is its own column of the tuning table
        entry = {"name": f"{name}-{label}", "method": base.method.split(" (")[0], "scheme": base.scheme, "tunes": name,
                 **({"criterion": CRITERIA[name]} if name in CRITERIA else {}),
                 "heterogeneity": base.heterogeneity, **settings}
        out.append("[[row]]\n" + tomli_w.dumps({k: v for k, v in entry.items() if v is not None}))
Path(here / "tuning.toml").write_text("\n".join(out))
