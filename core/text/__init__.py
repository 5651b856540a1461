"""Text conditioning: all-MiniLM-L6-v2 (a 6-layer BERT) in JAX/Flax for prompt features.

`TextEncoder` is the entry point; `minilm` holds the pure model functions and `tokenizer` the
WordPiece front end.
"""

from core.text.encoder import (
    INSTALL_COMMAND,
    ModelFilesNotFoundError,
    TextEncoder,
    locate_model_dir,
)
from core.text.minilm import (
    MiniLMConfig,
    params_from_safetensors,
    sentence_embedding,
    token_features,
)
from core.text.tokenizer import MAX_TOKENS, TokenBatch, WordPieceTokenizer

__all__ = [
    "INSTALL_COMMAND",
    "MAX_TOKENS",
    "MiniLMConfig",
    "ModelFilesNotFoundError",
    "TextEncoder",
    "TokenBatch",
    "WordPieceTokenizer",
    "locate_model_dir",
    "params_from_safetensors",
    "sentence_embedding",
    "token_features",
]
