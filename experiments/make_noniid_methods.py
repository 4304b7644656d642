"""Writes experiments/noniid_methods.toml, issue 15's comparison grid: every method x H x u.

    python experiments/make_noniid_methods.py
"""
from pathlib import Path

from fedcdl.launch.tables import load_table

methods = [  # name, method label, scheme, settings
    ("dronet", "DroNet", "DFL ring", {"mode": "dfl", "algo": "plain"}),
    ("fadnet", "FADNet", "DFL ring", {"mode": "dfl", "algo": "plain", "model": "fadnet"}),
    ("cdl", "CDL (output, Bernoulli, beta)", "DFL ring", {"mode": "dfl", "algo": "cdl"}),
    ("cdl-eq10", "CDL, weight 1 on the backbone (Eq. 10)", "DFL ring", {"mode": "dfl", "algo": "cdl", "cdl_weight": "one"}),
    ("cdl-gaussian", "CDL, Gaussian H", "DFL ring", {"mode": "dfl", "algo": "cdl", "cdl_divergence": "gaussian"}),
    ("cdl-features", "CDL on the features", "DFL ring", {"mode": "dfl", "algo": "cdl", "cdl_on": "features"}),
    ("cdl-projection-softmax", "CDL, softmax KL on a projection", "DFL ring",
     {"mode": "dfl", "algo": "cdl", "cdl_on": "projection", "cdl_divergence": "softmax"}),
    ("cdl-expert", "CDL, local-expert sub-network", "DFL ring", {"mode": "dfl", "algo": "cdl", "cdl_sub": "expert"}),
    ("cdl-snapshot", "CDL, pre-mix snapshot sub-network", "DFL ring", {"mode": "dfl", "algo": "cdl", "cdl_sub": "snapshot"}),
    ("cdl-tuned", "CDL (Eq. 10, eval targets, lambda 2)", "DFL ring", {"mode": "dfl", "algo": "cdl"}),
    ("moon-dfl", "MOON", "DFL ring", {"mode": "dfl", "algo": "moon"}),
    ("tracking", "Gradient tracking (DSGT)", "DFL ring", {"mode": "dfl", "algo": "tracking"}),
    ("fedavg", "FedAvg", "SFL", {"mode": "sfl", "algo": "plain"}),
    ("fedprox", "FedProx", "SFL", {"mode": "sfl", "algo": "fedprox"}),
    ("moon-sfl", "MOON", "SFL", {"mode": "sfl", "algo": "moon"}),
    ("scaffold", "SCAFFOLD", "SFL", {"mode": "sfl", "algo": "scaffold"}),
    ("fedbn", "FedBN", "SFL", {"mode": "sfl", "algo": "fedbn"}),
    ("ditto", "Ditto", "SFL", {"mode": "sfl", "algo": "ditto"}),
    ("fedadam", "FedAdam", "SFL", {"mode": "sfl", "algo": "fedadam"}),
]
# Each tuned method takes its row of experiments/methods.toml, which --tune writes the tuning
# file's choices into (experiments/tuning.toml, results/tuning-small.md): one source of the values.
TUNED_FROM = {"dronet": "dronet", "cdl-tuned": "cdl", "moon-dfl": "moon-dfl", "moon-sfl": "moon-dfl",
              "tracking": "tracking", "fedavg": "fedavg", "fedprox": "fedprox", "scaffold": "scaffold",
              "fedbn": "fedbn", "ditto": "ditto", "fedadam": "fedadam"}
tuned = {row.name: row for row in load_table(Path(__file__).resolve().parent / "methods.toml").rows}
methods = [(name, tuned[TUNED_FROM[name]].method, scheme,  # the label too: it names the tuned values
            {**settings, **{k: v for k, v in tuned[TUNED_FROM[name]].settings.items()
                            if k not in ("heterogeneity", "mode", "algo")}})
           if name in TUNED_FROM else (name, label, scheme, settings) for name, label, scheme, settings in methods]
out = ['''# Issue 15: CDL's readings and the field's methods against client drift, on the heterogeneity
# dial. Every method at H in {0, 1} (0: frames dealt IID; 1: the strongest preset) and u in {1, 5}
# local steps on the same compute (100 steps a silo at `small`), Gaia, 5 seeds, every row against
# DroNet at the same H and u; the table shows RMSE / MAE mean +- std over seeds, the per-silo
# spread and bytes on the wire per round. Written by experiments/make_noniid_methods.py: edit the
# methods there, not the rows here.
#
#   fedcdl table experiments/noniid_methods.toml --scale smoke
#   fedcdl table experiments/noniid_methods.toml --scale small --seeds 0,1,2,3,4

[table]
name = "noniid_methods"
title = "Non-IID methods on the heterogeneity dial (Gaia)"
margin = 0.005          # the equivalence margin of every verdict, RMSE
published = { scale = "small", seeds = [0, 1, 2, 3, 4] }
algo = "plain"
topology = "gaia"
overlay = "ring"

[scale.smoke]
data_preset = "tiny"
image_size = 64
rounds = 6
batch_size = 8
eval_every = 3

[scale.small]          # the campaign on a shared 2-core machine: 32 px, 120 frames a silo, 100 steps a silo
data_preset = "small"
image_size = 32
per_silo = 120
test_size = 550
rounds = 100
batch_size = 8
eval_every = 20

[scale.paper]
data_preset = "gaia"
image_size = 200
rounds = 3600
batch_size = 32
lr = 0.001
eval_every = 100
deadline_s = 600.0

[[row]]
name = "constant"
method = "Constant"
scheme = "-"
baseline = "constant"
''']
for h in (0.0, 1.0):
    for u in (1, 5):
        for name, label, scheme, settings in methods:
            body = "\n".join((f'"{k}"' if "." in k else k) + f" = {v!r}".replace("'", '"') for k, v in settings.items())
            out.append(f'''
[[row]]
name = "{name}-h{h:g}-u{u}"
method = "{label}"
scheme = "{scheme}, H = {h:g}, u = {u}"
heterogeneity = {h}
local_steps = {u}
{body}
{"small = { rounds = 20, eval_every = 10 }" + chr(10) if u == 5 else ""}{"" if name == "dronet" else f'compare = "dronet-h{h:g}-u{u}"' + chr(10)}''')
(Path(__file__).resolve().parent / "noniid_methods.toml").write_text("".join(out))
