"""Memory bank (tau_m rule, bound policy, safetensors), attention read-out and L_lang by hand."""

import math

import pytest
import torch

from omgs_engine.semantics.memory import MemoryBank, MemoryReadout, language_loss


def _at(cos: float) -> torch.Tensor:
    return torch.tensor([cos, math.sqrt(1 - cos * cos), 0.0])


def test_tau_rule_appends_only_below_threshold():
    bank = MemoryBank(3, tau=0.9)
    assert bank.update(torch.tensor([[1.0, 0.0, 0.0]])).tolist() == [True]
    assert bank.update(_at(0.91)[None]).tolist() == [False]  # cos 0.91 >= 0.9: represented already
    assert len(bank) == 1
    assert bank.update(_at(0.89)[None]).tolist() == [True]  # cos 0.89 < 0.9 to the only entry
    assert len(bank) == 2
    # within one call, later embeddings see the earlier ones: the second copy is not appended
    e = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 2.0]])
    assert bank.update(e).tolist() == [True, False]
    assert torch.allclose(bank.entries[-1], torch.tensor([0.0, 0.0, 1.0]))
    # zero rows (regions with no embedding) are ignored
    assert bank.update(torch.zeros(1, 3)).tolist() == [False]


def test_full_bank_merges_into_nearest():
    bank = MemoryBank(3, tau=0.9, max_size=2)
    bank.update(torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))
    out = bank.update(torch.tensor([[0.6, 0.0, 0.8]]))  # cos 0.6 and 0: new, but the bank is full
    assert out.tolist() == [False] and len(bank) == 2 and bank.merged == 1
    # nearest is entry 0 (count 1): normalise(1 * (1, 0, 0) + (0.6, 0, 0.8)) = (1.6, 0, 0.8) / sqrt(3.2)
    assert torch.allclose(bank.entries[0], torch.tensor([1.6, 0.0, 0.8]) / math.sqrt(3.2))
    assert bank.counts.tolist() == [2, 1]


def test_save_load_roundtrip(tmp_path):
    bank = MemoryBank(4, tau=0.8, max_size=10)
    bank.update(torch.eye(4)[:3])
    bank.save(tmp_path / "bank.safetensors")
    back = MemoryBank.load(tmp_path / "bank.safetensors")
    assert (back.dim, back.tau, back.max_size) == (4, 0.8, 10)
    assert torch.equal(back.entries, bank.entries) and torch.equal(back.counts, bank.counts)


def test_readout_by_hand():
    # W_proj = ln(3) I, F = (1, 0), M = I: logits (ln 3, 0) -> softmax (3/4, 1/4) -> F_hat = (0.75, 0.25)
    r = MemoryReadout(2, 2, temperature=1.0)
    with torch.no_grad():
        r.proj.weight.copy_(math.log(3.0) * torch.eye(2))
    memory = torch.eye(2)
    assert torch.allclose(r(torch.tensor([[1.0, 0.0]]), memory), torch.tensor([[0.75, 0.25]]))
    # temperature 2 with W_proj = 2 ln 3 I gives the same
    r2 = MemoryReadout(2, 2, temperature=2.0)
    with torch.no_grad():
        r2.proj.weight.copy_(2 * math.log(3.0) * torch.eye(2))
    assert torch.allclose(r2(torch.tensor([[1.0, 0.0]]), memory), torch.tensor([[0.75, 0.25]]))
    # W_proj is D x d: d = 2 features into a D = 3 memory
    r3 = MemoryReadout(2, 3)
    assert r3.proj.weight.shape == (3, 2)
    with pytest.raises(ValueError):
        r3(torch.ones(1, 2), torch.zeros(0, 3))


def test_readout_without_memory_is_linear_decoder():
    r = MemoryReadout(2, 3, use_memory=False)
    with torch.no_grad():
        r.proj.weight.copy_(torch.tensor([[1.0, 0.0], [0.0, 2.0], [1.0, 1.0]]))
    assert torch.allclose(r(torch.tensor([[1.0, 1.0]]), None), torch.tensor([[1.0, 2.0, 2.0]]))


def test_language_loss_by_hand():
    # pixel 1: cos 0 -> 1, squared distance 2 -> 3. pixel 2: cos 1 -> 0, squared distance 1 -> 1. Mean 2.
    pred = torch.tensor([[1.0, 0.0], [2.0, 0.0]])
    target = torch.tensor([[0.0, 1.0], [1.0, 0.0]])
    assert language_loss(pred, target).item() == pytest.approx(2.0)
    assert language_loss(target, target).item() == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(ValueError):
        language_loss(pred, target[:1])
