#!/usr/bin/env python3
"""Writes tests/fixtures/pth/, small files written by real PyTorch for the .pth reader's tests
(src/train/pth/tests.rs asserts the values written here).

The committed files were written by torch 2.13.0 (PyPI's wheel, 2.13.0+cu130) on Python 3.11,
on a CPU-only machine, with:

    python3 -m venv /tmp/refvenv && /tmp/refvenv/bin/pip install torch==2.13.0
    /tmp/refvenv/bin/python scripts/make-pth-fixture.py

Values are arange-based, so they are the same on every run; the archives' bytes are not
(torch.save records a random .data/serialization_id). The version that wrote them goes to
torch-version.txt beside them.
"""
import collections
import pathlib

import torch
import torch.serialization
from torch.utils.serialization import config

out = pathlib.Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "pth"
out.mkdir(parents=True, exist_ok=True)


def tensors():
    """One of each dtype wrizz reads, views sharing a storage, a tied pair, a Parameter."""
    base = torch.arange(12, dtype=torch.float32).reshape(3, 4)
    tied = torch.arange(4, dtype=torch.float32) - 2
    return collections.OrderedDict(
        [
            ("conv.weight", torch.arange(24, dtype=torch.float32).reshape(2, 3, 2, 2) / 8),
            ("base", base),
            # Both share base's storage: torch.save writes that storage once.
            ("base.slice", base[1:, 1:3]),  # offset 5, stride (4, 1)
            ("base.t", base.t()),  # stride (1, 4)
            ("half", (torch.arange(6) * 0.5 - 1).half()),
            ("bf16", (torch.arange(4) * 0.25).bfloat16().reshape(2, 2)),
            ("f64", torch.arange(3, dtype=torch.float64) / 3),
            ("bn.num_batches_tracked", torch.tensor(7)),
            ("i32", torch.arange(-2, 2, dtype=torch.int32)),
            ("i16", torch.tensor([-300, 300], dtype=torch.int16)),
            ("i8", torch.tensor([-128, 0, 127], dtype=torch.int8)),
            ("u8", torch.tensor([0, 128, 255], dtype=torch.uint8)),
            ("mask", torch.tensor([True, False, True])),
            ("empty", torch.zeros(0, 3)),
            # The same tensor object twice, as tied weights are: pickled once, then by memo.
            ("tied.a", tied),
            ("tied.b", tied),
            ("param", torch.nn.Parameter(torch.arange(3, dtype=torch.float32))),
        ]
    )


torch.save(tensors(), out / "tensors.pth")

# As saved from a model on a GPU: the storages' location is 'cuda:0'. torch.save takes it from
# location_tag; there is no GPU here, so that is what is patched.
real_location_tag = torch.serialization.location_tag
torch.serialization.location_tag = lambda storage: "cuda:0"
try:
    torch.save(tensors(), out / "tensors-cuda.pth")
finally:
    torch.serialization.location_tag = real_location_tag

# Without CRC-32s (the zip entries record 0), which torch.load accepts.
config.save.compute_crc32 = False
try:
    torch.save(tensors(), out / "tensors-nocrc.pth")
finally:
    config.save.compute_crc32 = True

# The format before PyTorch 1.6: a bare pickle, which wrizz refuses.
torch.save(tensors(), out / "tensors-legacy.pth", _use_new_zipfile_serialization=False)

# A training checkpoint: the state_dict under model_state_dict, beside an Adam state.
linear = torch.nn.Linear(2, 1)
with torch.no_grad():
    linear.weight.copy_(torch.tensor([[0.5, -0.25]]))
    linear.bias.fill_(0.125)
adam = torch.optim.Adam(linear.parameters(), lr=1e-3)
linear(torch.ones(1, 2)).sum().backward()
adam.step()
torch.save(
    {
        "epoch": 3,
        "model_state_dict": collections.OrderedDict(
            [("weight", torch.tensor([[0.5, -0.25]])), ("bias", torch.tensor([0.125]))]
        ),
        "optimizer_state_dict": adam.state_dict(),
        "loss": 0.25,
    },
    out / "checkpoint-dict.pth",
)

# torch.save(model): the whole module pickled by its class, not a state_dict.
torch.save(torch.nn.Linear(2, 1), out / "whole-module.pth")

(out / "torch-version.txt").write_text(torch.__version__ + "\n")
print("wrote", sorted(p.name for p in out.iterdir()), "with torch", torch.__version__)
