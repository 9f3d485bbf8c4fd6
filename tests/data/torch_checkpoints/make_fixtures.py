"""Writes the PyTorch checkpoints that ``tests/test_torch_checkpoint.py`` reads without torch.

Run with PyTorch installed (``pip install torch``), from this folder::

    python make_fixtures.py

It writes ``zip.ckpt`` (``torch.save``'s default format since PyTorch 1.6), ``legacy.ckpt``
(``_use_new_zipfile_serialization=False``, the format of PyTorch 0.4-1.5) and ``expected.npz``
(what a reader must find in either: every tensor as float32 / its own dtype, by flattened key).
The checkpoint is laid out as the official CT-MVSNet ``train.py`` saves one (``{"epoch", "model",
"optimizer"}``, DataParallel's ``module.`` prefix) and holds the tensor kinds a state_dict can
hold: float32 / float16 / bfloat16 / int64 / bool, a 0-d ``num_batches_tracked``, parameters,
a transposed (non-contiguous) tensor, two views of one storage at different offsets, and an
object no reader should import (``argparse.Namespace``, as some training scripts save ``args``).
"""

import argparse
from collections import OrderedDict

import numpy as np
import torch

torch.manual_seed(0)
conv = torch.nn.Conv2d(3, 4, 3)
bn = torch.nn.BatchNorm2d(4)
bn(conv(torch.randn(2, 3, 8, 8)))  # running statistics that are not the defaults
base = torch.arange(24, dtype=torch.float32).reshape(4, 6)
model = OrderedDict()
for name, value in conv.state_dict().items():
    model[f"module.feature.conv0.{name}"] = value
for name, value in bn.state_dict().items():
    model[f"module.feature.bn0.{name}"] = value
model["module.half"] = torch.linspace(-2, 2, 7).half()
model["module.bf16"] = torch.linspace(-3, 3, 5).bfloat16()
model["module.mask"] = torch.tensor([True, False, True])
model["module.transposed"] = base.t()  # strides (1, 6)
model["module.view_a"], model["module.view_b"] = base.view(-1)[2:8], base.view(-1)[10:22].view(3, 4)
model["module.param"] = torch.nn.Parameter(torch.randn(2, 3))
optimizer = torch.optim.Adam(conv.parameters(), lr=1e-3)
conv.weight.sum().backward()
optimizer.step()
checkpoint = {"epoch": 15, "model": model, "optimizer": optimizer.state_dict(),
              "args": argparse.Namespace(lr=1e-3, ndepths="48,32,8")}

torch.save(checkpoint, "zip.ckpt")
torch.save(checkpoint, "legacy.ckpt", _use_new_zipfile_serialization=False)
expected = {f"model/{k}": (v.float() if v.dtype == torch.bfloat16 else v).detach().numpy()
            for k, v in model.items()}
for index, state in checkpoint["optimizer"]["state"].items():
    for key, value in state.items():
        expected[f"optimizer/state/{index}/{key}"] = value.numpy()
np.savez("expected.npz", **expected)
