"""Parity switch for the fedcdl differential run (not reference behaviour): the main branch of
CDL_FADNet alone, its modules created in the same order so one seed draws the same weights,
trained on MSE only with the labels rounded to 0.01 as the CDL model's fit_batch does."""
from collections import OrderedDict

import torch
import torch.nn as nn

from .CDL_FADNet import Conv2d, Driving_CDL_FADNet, FEATURE_SIZE, NUMBER_CLASSES, Normalize, round_tensor
from utils.optim import get_optimizer, get_lr_scheduler


def _block(c_in, c_out):
    return nn.Sequential(OrderedDict([
        ('batch_norm', nn.BatchNorm2d(c_in)), ('relu', nn.ReLU()),
        ('conv2d', Conv2d(c_in, c_out, (3, 3), stride=2)),
        ('batch_norm_1', nn.BatchNorm2d(c_out)), ('relu_1', nn.ReLU()),
        ('conv2d_2', Conv2d(c_out, c_out, (3, 3)))]))


class ResNet8(nn.Module):
    def __init__(self):
        super().__init__()
        self.norm = nn.Sequential(Normalize([0.5], [0.5]), nn.ReLU())
        self.conv1 = Conv2d(1, 32, (5, 5), stride=2)
        self.max_pool1 = nn.MaxPool2d((3, 3), 2)
        self.res_block1 = _block(32, 32)
        self.conv2 = Conv2d(32, 32, (1, 1), stride=2)
        self.res_block2 = _block(32, 64)
        self.conv3 = Conv2d(32, 64, (1, 1), stride=2)
        self.res_block3 = _block(64, 128)
        self.conv4 = Conv2d(64, 128, (1, 1), stride=2)
        self.dropout = nn.Dropout2d(p=0.5)
        self.relu = nn.ReLU()
        self.fc = nn.Linear(FEATURE_SIZE, NUMBER_CLASSES)

    def infer(self, inputs):
        x = self.max_pool1(self.conv1(self.norm(inputs)))
        x = self.conv2(x) + self.res_block1(x)
        x = self.conv3(x) + self.res_block2(x)
        x = self.conv4(x) + self.res_block3(x)
        return self.fc(self.dropout(self.relu(x.view(inputs.shape[0], -1))))

    forward = infer


class Driving_ResNet8(Driving_CDL_FADNet):
    def __init__(self, criterion, metric, device, optimizer_name="adam", lr_scheduler="sqrt",
                 initial_lr=1e-3, epoch_size=1, beta_supp=1.0):
        self.net = ResNet8().to(device)
        self.criterion, self.criterion_supp = criterion
        self.metric, self.device = metric, device
        self.optimizer = get_optimizer(optimizer_name, self.net, initial_lr)
        self.lr_scheduler = get_lr_scheduler(self.optimizer, lr_scheduler, epoch_size)
        self.beta_supp = beta_supp

    def fit_batch(self, iterator, round=0, update=True):
        self.net.train()
        x, y = next(iter(iterator))
        x = x.to(self.device)
        y = round_tensor(y.unsqueeze(-1).to(self.device), decimals=2)
        self.optimizer.zero_grad()
        loss = self.criterion(self.net(x), y)
        loss.backward()
        if update:
            self.optimizer.step()
        return loss.item(), 0.0
