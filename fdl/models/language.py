"""Instructions -> token ids -> embeddings.

    tok = InstructionTokenizer.from_instructions(train_instructions)
    ids, mask = tok.encode(["Insert the USB plug."], max_len=16)   # (N, L) int64, (N, L) bool
    tok.vocab                                                     # plain list[str], for checkpoints

Word level: lowercase, words are runs of letters/digits (punctuation dropped). [PAD] = 0, [UNK] = 1,
then the sorted set of training words, so the same instructions always give the same vocabulary.
An instruction longer than max_len is an error (raise
model.max_instruction_tokens), never truncated.
"""

from __future__ import annotations

import re

import torch
from torch import nn

PAD, UNK = "[PAD]", "[UNK]"
PAD_ID, UNK_ID = 0, 1
_WORD = re.compile(r"[a-z0-9]+")


def words(text: str) -> list[str]:
    return _WORD.findall(text.lower())


class InstructionTokenizer:
    def __init__(self, vocab: list[str]):
        vocab = list(vocab)
        if vocab[:2] != [PAD, UNK]:
            raise ValueError(f"a vocabulary starts with {[PAD, UNK]}, got {vocab[:2]}")
        if len(set(vocab)) != len(vocab):
            raise ValueError("the vocabulary has duplicate entries")
        self.vocab = vocab
        self._ids = {w: i for i, w in enumerate(vocab)}

    @classmethod
    def from_instructions(cls, instructions: list[str]) -> InstructionTokenizer:
        return cls([PAD, UNK] + sorted({w for text in instructions for w in words(text)}))

    def __len__(self) -> int:
        return len(self.vocab)

    def encode(self, instructions: list[str], max_len: int) -> tuple[torch.Tensor, torch.Tensor]:
        """list of N strings -> ids (N, max_len) int64 (0 = padding), mask (N, max_len) bool
        (True = real token)."""
        ids = torch.zeros(len(instructions), max_len, dtype=torch.long)
        for row, text in enumerate(instructions):
            seq = [self._ids.get(w, UNK_ID) for w in words(text)]
            if len(seq) > max_len:
                raise ValueError(
                    f"instruction {text!r} has {len(seq)} words, more than "
                    f"model.max_instruction_tokens={max_len}: raise it"
                )
            ids[row, : len(seq)] = torch.tensor(seq, dtype=torch.long)
        return ids, ids != PAD_ID

    def decode(self, ids: torch.Tensor) -> list[str]:
        return [" ".join(self.vocab[i] for i in row.tolist() if i != PAD_ID) for row in ids]


class InstructionEmbedding(nn.Module):
    """ids (B, L) -> (B, L, d): token embedding ([PAD] maps to zero) + learned
    position embedding."""

    def __init__(self, vocab_size: int, d_model: int, max_len: int):
        super().__init__()
        self.vocab_size, self.max_len = vocab_size, max_len
        self.token = nn.Embedding(vocab_size, d_model, padding_idx=PAD_ID)
        nn.init.normal_(self.token.weight, std=0.02)
        with torch.no_grad():
            self.token.weight[PAD_ID].zero_()
        self.position = nn.Parameter(torch.randn(max_len, d_model) * 0.02)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        if tokens.ndim != 2 or tokens.shape[1] > self.max_len:
            raise ValueError(f"tokens must be (B, L <= {self.max_len}), got {tuple(tokens.shape)}")
        if tokens.dtype != torch.long:
            raise ValueError(f"tokens must be int64 ids, got {tokens.dtype}")
        return self.token(tokens) + self.position[: tokens.shape[1]]
