"""The reference-parity harness (bench/reference/): its edits to the reference's files and its
table, on hand-made folders; the reference itself is never needed here."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

HARNESS = Path(__file__).resolve().parents[1] / "bench" / "reference"

# the lines of the reference's files that switches.py anchors on, nothing else of them
ANCHORS = {
    "utils/args.py": "        choices=['CDL_FADNet'],\n    if args_list:\n        args = parser.parse_args(args_list)\n",
    "main.py": "    torch.manual_seed(1204)\n    loggs_dir = os.path.join(\"loggs\")\n",
    "communication.py": ("    initial_lr=self.initial_lr, epoch_size=self.epoch_size)\n"
                         "                                      epoch_size=self.epoch_size)\n"
                         "        if (self.round_idx - 1) == 0:\n            return None\n"),
    "utils/utils.py": ("from models.driving.CDL_FADNet import Driving_CDL_FADNet\n"
                       "    else:\n        raise NotImplementedError\n\n\ndef get_iterator(name):\n"),
}


def fake_tree(root: Path) -> Path:
    for rel, text in ANCHORS.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)
    return root


def switches(root: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(HARNESS / "switches.py"), str(root)], capture_output=True, text=True)


def test_the_switches_are_added_once_and_save_before_the_references_early_return(tmp_path):
    root = fake_tree(tmp_path)
    assert switches(root).returncode == 0
    first = {rel: (root / rel).read_text() for rel in ANCHORS}
    assert "'ResNet8'" in first["utils/args.py"] and "--save_only" in first["utils/args.py"]
    assert "1204 + parse_args().seed" in first["main.py"]
    comm = first["communication.py"]
    assert comm.count("seed=1234 + args.seed") == 2
    assert comm.index("self.save_models(round=self.round_idx)") < comm.index("(self.round_idx - 1) == 0")
    assert "Driving_ResNet8" in first["utils/utils.py"]
    assert switches(root).returncode == 0  # again: nothing changes
    assert {rel: (root / rel).read_text() for rel in ANCHORS} == first


def test_a_reference_without_an_anchor_is_named_not_half_edited(tmp_path):
    root = fake_tree(tmp_path)
    (root / "main.py").write_text("print('another version')\n")
    result = switches(root)
    assert result.returncode != 0 and "main.py" in result.stderr and "torch.manual_seed(1204)" in result.stderr


def test_the_parity_table_gives_mean_sample_std_and_the_difference_with_its_error(tmp_path):
    ref, fed = [0.15, 0.16, 0.17], [0.16, 0.16, 0.19]
    for seed, (r, f) in enumerate(zip(ref, fed)):
        run = tmp_path / "refruns" / f"ref-s{seed}-r300"
        run.mkdir(parents=True)
        (run / "eval_round_300.json").write_text(json.dumps({"rmse": r, "mae": r / 2}))
        (run / "time.txt").write_text("\tUser time (seconds): 1100.0\n\tSystem time (seconds): 100.0\n")
        out = tmp_path / "fedruns" / f"base-s{seed}-r300"
        out.mkdir(parents=True)
        (out / "summary.json").write_text(json.dumps({"rmse": f, "mae": f / 2}))
    table = subprocess.run([sys.executable, str(HARNESS / "compare.py"), str(tmp_path), "300"],
                           capture_output=True, text=True, check=True).stdout
    lines = {line.split(" |")[0].lstrip("| "): line for line in table.splitlines()}
    assert f"0.1600 ± {np.std(ref, ddof=1):.4f}" in lines["reference ResNet-8"]
    assert "| 20.0 |" in lines["reference ResNet-8"] and lines["fedcdl base"].endswith("| - |")
    assert "0.1600 / 0.1600 / 0.1900" in lines["fedcdl base"]
    se = np.sqrt(np.var(fed, ddof=1) / 3 + np.var(ref, ddof=1) / 3)
    assert (f"fedcdl base minus reference, RMSE: {np.mean(fed) - np.mean(ref):+.4f} "
            f"(standard error of the difference {se:.4f};") in table
