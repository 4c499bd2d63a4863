"""Feature fusion over the window's frame pairs: external-memory attention (Eqs. 4-9) or a two-layer LSTM.

Tokens: one per frame pair, F = [F_V; F_I] (Eq. 4), so a window of S pairs is a sequence (B, S, d) with
d = len(F_V) + len(F_I). The attention runs over this token axis: it takes the place of the LSTM over time that
VINet uses, which is what the paper says the memory attention replaces.

External-memory attention (EMA), per window:
    Q = W_q F,  K = W_k F,  V = W_v F                                   (Eq. 5)
    Q_att = Norm(Q M_Q1^T) M_Q2,  K_att = Norm(K M_K1^T) M_K2           (Eqs. 7, 8)
    A = Softmax(Q_att K_att^T / sqrt(d) + causal mask) V                (Eq. 6 with Q_att, K_att)
    F_att = alpha(A) + F,   alpha = a linear layer W_alpha              (Eq. 9)
M_Q1, M_Q2, M_K1, M_K2 are learnable (memory_size, d) memories, implemented as bias-free linear layers.

Choices where the paper is vague, and why:
- Norm: softmax over the memory axis of each token (each row of Q M_Q1^T is a distribution over the memory slots,
  so Q_att is a convex mix of the rows of M_Q2). External attention (Guo et al.) uses double normalisation: a
  softmax over the TOKEN axis then an L1 norm over memory slots. Its first step mixes all tokens of the window into
  every token's Q_att, which breaks causality (output k would depend on pairs after k) and makes a token's output
  depend on the window length; a per-token softmax keeps the memories' role (a dataset-wide dictionary that Q and
  K are re-expressed in) and lets a causal mask hold.
- Scaling 1/sqrt(d) inside the softmax (the paper's Eq. 6 has none): without it the logits grow with d and the
  softmax saturates at initialisation (standard scaled dot-product attention).
- Causal mask: token k attends to tokens j <= k only, so streaming at frame k uses frames <= k (tested).
- Memory size: a config value (`memory_size`); the paper gives none. The paper-scale value was chosen to meet the
  paper's parameter count (see configs/model/ema_vio_paper.yaml).
The LSTM variant (VINet-like): a stacked LSTM over the same tokens (causal by construction).
"""
from __future__ import annotations

import math

import torch
from torch import nn

from network.config import FusionConfig


class ExternalMemoryAttention(nn.Module):
    """Causal external-memory self-attention fusion.

    Shape: forward(F (B, S, d), causal=True) -> F_att (B, S, d).
    """

    def __init__(self, dim: int, memory_size: int):
        super().__init__()
        self.dim = dim
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(dim, dim)
        self.v = nn.Linear(dim, dim)
        self.mem_q1 = nn.Linear(dim, memory_size, bias=False)  # Q M_Q1^T
        self.mem_q2 = nn.Linear(memory_size, dim, bias=False)  # (.) M_Q2
        self.mem_k1 = nn.Linear(dim, memory_size, bias=False)
        self.mem_k2 = nn.Linear(memory_size, dim, bias=False)
        self.alpha = nn.Linear(dim, dim)

    def forward(self, feats: torch.Tensor, causal: bool = True) -> torch.Tensor:
        q, k, v = self.q(feats), self.k(feats), self.v(feats)
        q_att = self.mem_q2(torch.softmax(self.mem_q1(q), dim=-1))
        k_att = self.mem_k2(torch.softmax(self.mem_k1(k), dim=-1))
        logits = q_att @ k_att.transpose(-1, -2) / math.sqrt(self.dim)
        if causal:
            S = feats.shape[-2]
            future = torch.ones(S, S, dtype=torch.bool, device=feats.device).triu(1)
            logits = logits.masked_fill(future, float("-inf"))
        attended = torch.softmax(logits, dim=-1) @ v
        return self.alpha(attended) + feats


class LstmFusion(nn.Module):
    """VINet-like fusion: a stacked LSTM over the window's tokens.

    Shape: forward(F (B, S, d)) -> (B, S, lstm_hidden).
    """

    def __init__(self, dim: int, hidden: int, layers: int):
        super().__init__()
        self.lstm = nn.LSTM(dim, hidden, layers, batch_first=True)

    def forward(self, feats: torch.Tensor, causal: bool = True) -> torch.Tensor:
        return self.lstm(feats)[0]


def build_fusion(cfg: FusionConfig, dim: int) -> tuple[nn.Module, int]:
    """The fusion block for tokens of length `dim`, and the length of its output features."""
    if cfg.kind == "ema":
        return ExternalMemoryAttention(dim, cfg.memory_size), dim
    return LstmFusion(dim, cfg.lstm_hidden, cfg.lstm_layers), cfg.lstm_hidden
