"""Add the three parity switches to a CPU-edited aioz-ai/CDL checkout (argument: its folder).
Not reference behaviour, each off by default: ``--model ResNet8`` (resnet8_switch.py, the main
branch alone), ``--seed S`` (offsets its fixed seeds 1204 and 1234 by S; 0 is the original),
``--save_only`` (write_logs saves the silos' weights and skips its slow stale-model evaluation)."""
import sys
from pathlib import Path

root = Path(sys.argv[1])


def edit(rel: str, old: str, new: str) -> None:
    path = root / rel
    text = path.read_text()
    if new in text:
        return  # already applied
    if text.count(old) != 1:
        raise SystemExit(f"{path}: expected the text {old!r} once, found it {text.count(old)} times")
    path.write_text(text.replace(old, new))


edit("utils/args.py", "choices=['CDL_FADNet'],", "choices=['CDL_FADNet', 'ResNet8'],")
edit("utils/args.py", "    if args_list:\n",
     "    parser.add_argument('--seed', type=int, default=0, help='parity switch: offsets the seeds 1204 and 1234')\n"
     "    parser.add_argument('--save_only', action='store_true', help='parity switch: write_logs only saves the models')\n"
     "    if args_list:\n")
edit("main.py", "torch.manual_seed(1204)", "torch.manual_seed(1204 + parse_args().seed)")
edit("main.py", "    loggs_dir = os.path.join",
     "    if args.save_only:\n        raise SystemExit(0)\n    loggs_dir = os.path.join")
edit("communication.py", "initial_lr=self.initial_lr, epoch_size=self.epoch_size)",
     "initial_lr=self.initial_lr, epoch_size=self.epoch_size, seed=1234 + args.seed)")
edit("communication.py", "                                      epoch_size=self.epoch_size)",
     "                                      epoch_size=self.epoch_size, seed=1234 + args.seed)")
edit("communication.py", "        if (self.round_idx - 1) == 0:\n            return None\n",
     "        if self.args.save_only:\n            self.save_models(round=self.round_idx)\n            return None\n"
     "        if (self.round_idx - 1) == 0:\n            return None\n")
edit("utils/utils.py", "from models.driving.CDL_FADNet import Driving_CDL_FADNet\n",
     "from models.driving.CDL_FADNet import Driving_CDL_FADNet\nfrom models.driving.resnet8_switch import Driving_ResNet8\n")
edit("utils/utils.py", "    else:\n        raise NotImplementedError\n\n\ndef get_iterator",
     "    elif \"driving\" in name and model == \"ResNet8\":\n"
     "        criterion = [nn.MSELoss(), nn.KLDivLoss(reduction='batchmean')]\n"
     "        metric = [root_mean_squared_error, mean_absolute_error]\n"
     "        return Driving_ResNet8(criterion, metric, device, optimizer_name, lr_scheduler, initial_lr, epoch_size, beta_supp=beta_supp)\n"
     "    else:\n        raise NotImplementedError\n\n\ndef get_iterator")
print(f"switches in {root}")
