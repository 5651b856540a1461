"""all-MiniLM-L6-v2 in JAX against sentence-transformers reference embeddings."""

import json
from pathlib import Path

import numpy as np
import pytest

from core.text import (
    INSTALL_COMMAND,
    MAX_TOKENS,
    ModelFilesNotFoundError,
    TextEncoder,
    locate_model_dir,
)

FIXTURE = json.loads((Path(__file__).parent / "fixtures" / "minilm_reference.json").read_text())
SENTENCES: list[str] = FIXTURE["sentences"]
CLS, SEP = 101, 102


@pytest.fixture(scope="module")
def encoder() -> TextEncoder:
    return TextEncoder()


def test_embeddings_match_reference(encoder: TextEncoder) -> None:
    # One padded batch covers the empty string, punctuation and the long sentence together.
    ours = np.asarray(encoder.embed(SENTENCES))
    reference = np.asarray(FIXTURE["embeddings"])
    assert ours.shape == reference.shape == (len(SENTENCES), 384)
    np.testing.assert_allclose(np.linalg.norm(ours, axis=1), 1.0, atol=1e-5)
    cosine = (ours * reference).sum(axis=1) / np.linalg.norm(reference, axis=1)
    assert cosine.min() >= 0.9999, dict(zip(SENTENCES, cosine, strict=True))


def test_token_ids_match_reference(encoder: TextEncoder) -> None:
    expected = np.asarray(FIXTURE["input_ids_first3"])
    batch = encoder.tokenizer(SENTENCES[:3])
    assert batch.input_ids.dtype == batch.attention_mask.dtype == np.int32
    np.testing.assert_array_equal(batch.input_ids, expected)
    # Padding is [PAD] = 0 on the right, and exactly the padding is masked out.
    np.testing.assert_array_equal(batch.attention_mask, expected != 0)


def test_fixed_length_pads_and_rejects_overflow(encoder: TextEncoder) -> None:
    batch = encoder.tokenizer(SENTENCES[:3], length=16)
    assert batch.input_ids.shape == (3, 16)
    np.testing.assert_array_equal(batch.input_ids[:, :8], FIXTURE["input_ids_first3"])
    assert not batch.input_ids[:, 8:].any() and not batch.attention_mask[:, 8:].any()
    with pytest.raises(ValueError, match="more than the requested length"):
        encoder.tokenizer(SENTENCES[:3], length=7)


def test_long_text_truncated_to_max_tokens(encoder: TextEncoder) -> None:
    # The fixture's long sentence is 122 tokens, so repeat it to go well past 256.
    batch = encoder.tokenizer([SENTENCES[-1] * 3])
    assert batch.input_ids.shape == (1, MAX_TOKENS)
    assert batch.attention_mask.all()
    assert batch.input_ids[0, 0] == CLS and batch.input_ids[0, -1] == SEP


def test_padding_does_not_change_outputs(encoder: TextEncoder) -> None:
    alone = np.asarray(encoder.embed([SENTENCES[0]]))
    batched = np.asarray(encoder.embed([SENTENCES[0], SENTENCES[-1]]))
    np.testing.assert_allclose(batched[0], alone[0], atol=1e-5)

    short, short_mask = encoder.encode_tokens(SENTENCES[:1])
    padded, padded_mask = encoder.encode_tokens(SENTENCES[:1], length=32)
    assert short.shape == (1, 6, 384) and padded.shape == (1, 32, 384)
    assert short_mask.dtype == padded_mask.dtype == bool
    assert int(padded_mask.sum()) == 6 and np.isfinite(np.asarray(padded)).all()
    np.testing.assert_allclose(np.asarray(padded)[:, :6], np.asarray(short), atol=1e-4)


def test_missing_package_names_install_command(tmp_path: Path) -> None:
    with pytest.raises(ModelFilesNotFoundError, match="not installed") as missing_package:
        locate_model_dir("no_such_minilm_package")
    assert INSTALL_COMMAND in str(missing_package.value)
    with pytest.raises(ModelFilesNotFoundError) as missing_files:
        TextEncoder(model_dir=tmp_path)
    assert INSTALL_COMMAND in str(missing_files.value)
