"""WordPiece tokenisation for all-MiniLM-L6-v2, producing fixed-dtype numpy batches."""

from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
from tokenizers import Tokenizer

# sentence-transformers truncates all-MiniLM-L6-v2 inputs at 256 tokens ([CLS] and [SEP] included).
MAX_TOKENS = 256


class TokenBatch(NamedTuple):
    """A right-padded batch of token ids.

    input_ids: (B, L) int32, padded with the tokenizer's pad id (0 = [PAD]).
    attention_mask: (B, L) int32, 1 for real tokens and 0 for padding.
    """

    input_ids: np.ndarray
    attention_mask: np.ndarray


class WordPieceTokenizer:
    """Lower-casing BERT WordPiece tokenizer that adds [CLS] ... [SEP] and truncates."""

    def __init__(self, tokenizer_json: Path, max_tokens: int = MAX_TOKENS) -> None:
        """Load `tokenizer_json` and truncate every sequence to `max_tokens` tokens."""
        self._tokenizer = Tokenizer.from_file(str(tokenizer_json))
        # The shipped tokenizer.json pads every sequence to 128 and truncates at 128; padding is
        # done below instead so that the configured tokenizer is never mutated per call.
        self._tokenizer.no_padding()
        self._tokenizer.enable_truncation(max_length=max_tokens)
        self.pad_id = self._tokenizer.token_to_id("[PAD]")
        self.max_tokens = max_tokens

    def __call__(self, texts: Sequence[str], length: int | None = None) -> TokenBatch:
        """Tokenise `texts` (B strings) into a (B, L) batch.

        L is the longest sequence in the batch, or `length` when given so that a jitted model sees
        one shape for every batch. Raises ValueError if a sequence is longer than `length`, since
        silently cutting a prompt would change its meaning.
        """
        encodings = self._tokenizer.encode_batch(list(texts))
        longest = max((len(e.ids) for e in encodings), default=0)
        if length is None:
            length = longest
        elif longest > length:
            raise ValueError(
                f"a text has {longest} tokens, more than the requested length {length}"
            )
        input_ids = np.full((len(encodings), length), self.pad_id, dtype=np.int32)
        attention_mask = np.zeros((len(encodings), length), dtype=np.int32)
        for row, encoding in enumerate(encodings):
            input_ids[row, : len(encoding.ids)] = encoding.ids
            attention_mask[row, : len(encoding.ids)] = 1
        return TokenBatch(input_ids, attention_mask)
