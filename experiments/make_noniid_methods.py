"""Writes experiments/noniid_methods.toml, issue 15's comparison grid: every method x H x u.

    python experiments/make_noniid_methods.py
"""
from pathlib import Path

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
    ("moon-dfl", "MOON", "DFL ring", {"mode": "dfl", "algo": "moon"}),
    ("tracking", "Gradient tracking (DSGT)", "DFL ring", {"mode": "dfl", "algo": "tracking"}),
    ("fedavg", "FedAvg", "SFL", {"mode": "sfl", "algo": "plain"}),
    ("fedprox", "FedProx", "SFL", {"mode": "sfl", "algo": "fedprox"}),
    ("moon-sfl", "MOON", "SFL", {"mode": "sfl", "algo": "moon"}),
    ("scaffold", "SCAFFOLD", "SFL", {"mode": "sfl", "algo": "scaffold"}),
]
out = ['''# Issue 15: CDL's readings and the field's methods against client drift, on the heterogeneity
# dial. Every method at H in {0, 1} (0: frames dealt IID; 1: the strongest preset) and u in {1, 5}
# local steps, Gaia, 3 seeds; the table shows RMSE / MAE mean +- std over seeds, the per-silo
# spread and bytes on the wire per round. Written by experiments/make_noniid_methods.py: edit the
# methods there, not the rows here.
#
#   fedcdl table experiments/noniid_methods.toml --scale smoke
#   fedcdl table experiments/noniid_methods.toml --scale small --seeds 0,1,2

[table]
name = "noniid_methods"
title = "Non-IID methods on the heterogeneity dial (Gaia)"
published = { scale = "small", seeds = [0, 1, 2] }
algo = "plain"
topology = "gaia"
overlay = "ring"

[scale.smoke]
data_preset = "tiny"
image_size = 64
rounds = 6
batch_size = 8
eval_every = 3

[scale.small]          # the issue's scale: one core a run, u = 1: ~1 min (DroNet) to ~2.5 (CDL); u = 5: ~4.5 to ~8
data_preset = "small"
image_size = 64
rounds = 100
batch_size = 32
eval_every = 10
deadline_s = 300.0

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
            body = "\n".join(f"{k} = {v!r}".replace("'", '"') for k, v in settings.items())
            out.append(f'''
[[row]]
name = "{name}-h{h:g}-u{u}"
method = "{label}"
scheme = "{scheme}, H = {h:g}, u = {u}"
heterogeneity = {h}
local_steps = {u}
{body}
''')
(Path(__file__).resolve().parent / "noniid_methods.toml").write_text("".join(out))
