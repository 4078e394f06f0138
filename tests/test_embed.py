"""Sentence/token embeddings: MiniLM loaded offline, the on-disk cache, the hashing embedder."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from teamdfa.extract.embed import (
    CachedEmbedder,
    Embedder,
    EmbedError,
    HashingEmbedder,
    MiniLMConfig,
    MiniLMEmbedder,
    TokenEmbedder,
)


@pytest.fixture(scope="module")
def minilm():
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield MiniLMEmbedder()
    torch.set_num_threads(threads)


def cosine(a: np.ndarray, b: np.ndarray) -> float:
    return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))


# ---------------------------------------------------------------------- MiniLM
def test_minilm_sentence_embeddings(minilm):
    texts = ["Find the red flag.", "Search the arena for the red flag.", "Drive to the goal."]
    vectors = minilm.embed(texts)
    assert vectors.shape == (3, 384) and vectors.dtype == np.float32 and minilm.dim == 384
    assert np.allclose(np.linalg.norm(vectors, axis=1), 1.0, atol=1e-5)
    assert cosine(vectors[0], vectors[1]) > cosine(vectors[0], vectors[2]) + 0.2
    assert isinstance(minilm, Embedder) and isinstance(minilm, TokenEmbedder)
    assert minilm.embed([]).shape == (0, 384)


def test_minilm_is_deterministic_across_batches(minilm):
    texts = [f"Bring flag {i} to the switch, then wait near room {i % 3}." for i in range(9)]
    alone = np.concatenate([minilm.embed([t]) for t in texts])
    assert np.array_equal(minilm.embed(texts), minilm.embed(texts))
    assert np.allclose(minilm.embed(texts), alone, atol=1e-5)


def test_token_embeddings_see_word_order(minilm):
    texts = ["red flag then blue flag", "blue flag then red flag", "go"]
    pooled = minilm.embed(texts[:2])
    assert cosine(pooled[0], pooled[1]) > 0.95  # why the distiller needs tokens
    tokens = minilm.embed_tokens(texts)
    assert tokens.vectors.shape == (3, 7, 384) and tokens.vectors.dtype == np.float32
    assert tokens.lengths.tolist() == [7, 7, 3]
    assert tokens.tokens[0] == ("[CLS]", "red", "flag", "then", "blue", "flag", "[SEP]")
    assert not tokens.mask[2, 3:].any() and not tokens.vectors[2, 3:].any()
    first, second = tokens.unpadded()[:2]
    assert cosine(first[1], second[1]) < 0.95  # "red" first vs "blue" first: order shows


def test_offline_flags_are_set(minilm):
    import huggingface_hub.constants

    assert os.environ["HF_HUB_OFFLINE"] == "1" and os.environ["TRANSFORMERS_OFFLINE"] == "1"
    assert huggingface_hub.constants.HF_HUB_OFFLINE is True
    assert minilm.load_time_s > 0


def test_loading_attempts_no_network(tmp_path):
    # A fresh interpreter, online flags cleared, a proxy that refuses connections, and an
    # audit hook that records every socket connect and name lookup.
    program = """
import json, os, sys
calls = []
def hook(event, args):
    if event in ("socket.connect", "socket.getaddrinfo", "socket.gethostbyname"):
        calls.append(f"{event} {args[1:] if event == 'socket.connect' else args}"[:120])
sys.addaudithook(hook)
from teamdfa.extract.embed import MiniLMEmbedder
vectors = MiniLMEmbedder().embed(["find the red flag"])
from sentence_transformers import SentenceTransformer
try:  # a hub name must now fail at once, offline, instead of trying huggingface.co
    SentenceTransformer("sentence-transformers/all-MiniLM-L6-v2")
    hub = "loaded"
except Exception as error:
    hub = type(error).__name__
print(json.dumps({"calls": calls, "shape": list(vectors.shape), "hub": hub,
                  "flags": [os.environ["HF_HUB_OFFLINE"], os.environ["TRANSFORMERS_OFFLINE"]]}))
"""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("HF_", "TRANSFORMERS_"))}
    env.update(
        HTTPS_PROXY="http://127.0.0.1:9",
        HTTP_PROXY="http://127.0.0.1:9",
        HF_HOME=str(tmp_path),
        OMP_NUM_THREADS="1",
    )
    done = subprocess.run(
        [sys.executable, "-c", program], env=env, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr[-2000:]
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert report["calls"] == [] and report["shape"] == [1, 384]
    assert report["hub"] != "loaded"
    assert report["flags"] == ["1", "1"]


def test_bad_model_path_is_a_clear_error(tmp_path):
    with pytest.raises(EmbedError, match="no sentence-transformers model in"):
        MiniLMEmbedder(MiniLMConfig(model_path=str(tmp_path)))


def test_texts_are_checked(minilm):
    with pytest.raises(EmbedError, match="single string"):
        minilm.embed("find the flag")
    with pytest.raises(EmbedError, match="text 1 is int"):
        HashingEmbedder().embed(["ok", 3])


# ----------------------------------------------------------------------- cache
def test_cached_minilm_matches_and_persists(minilm, tmp_path):
    texts = ["Find the red flag.", "Go to the goal.", "Find the red flag."]
    cached = CachedEmbedder(minilm, tmp_path)
    vectors = cached.embed(texts)
    assert np.allclose(vectors, minilm.embed(texts), atol=1e-6)
    assert (cached.misses, cached.hits) == (2, 1)
    tokens = cached.embed_tokens(texts[:2])
    reopened = CachedEmbedder(minilm, tmp_path)
    assert np.array_equal(reopened.embed(texts), vectors)
    again = reopened.embed_tokens(texts[:2])
    assert np.array_equal(again.vectors, tokens.vectors) and again.tokens == tokens.tokens
    assert reopened.misses == 0 and reopened.hits == 5
    files = sorted(p.name for p in tmp_path.iterdir())
    assert "index.json" in files
    assert all(f == "index.json" or f.endswith(".safetensors") for f in files)
    index = json.loads((tmp_path / "index.json").read_text())
    assert index["embedders"] == [minilm.name] and len(index["shards"]) == 2


def test_cache_compacts_and_reports_corruption(tmp_path):
    inner = HashingEmbedder(8)
    cached = CachedEmbedder(inner, tmp_path)
    for i in range(4):
        cached.embed([f"text {i}"])
    assert len(list(tmp_path.glob("shard-*.safetensors"))) == 4
    before = cached.embed([f"text {i}" for i in range(4)])
    cached.compact()
    (shard,) = tmp_path.glob("shard-*.safetensors")
    reopened = CachedEmbedder(inner, tmp_path)
    assert np.array_equal(reopened.embed([f"text {i}" for i in range(4)]), before)
    assert reopened.misses == 0
    shard.write_bytes(b"\x00" * 20)
    with pytest.raises(EmbedError, match="corrupt embedding cache shard"):
        CachedEmbedder(inner, tmp_path).embed(["text 0"])


def test_cache_reads_only_the_shards_it_is_asked_for(tmp_path):
    inner = HashingEmbedder(8)
    writer = CachedEmbedder(inner, tmp_path)
    writer.embed(["first"])
    before = set(tmp_path.glob("shard-*.safetensors"))
    writer.embed(["second"])
    (second_shard,) = set(tmp_path.glob("shard-*.safetensors")) - before
    reader = CachedEmbedder(inner, tmp_path)
    assert len(reader) == 2  # the index reads the shard headers only
    second_shard.unlink()
    assert np.array_equal(reader.embed(["first"]), inner.embed(["first"]))
    assert reader.misses == 0
    with pytest.raises(EmbedError, match="embedding cache shard"):
        reader.embed(["second"])


def test_cache_keys_separate_embedders(tmp_path):
    small, large = (
        CachedEmbedder(HashingEmbedder(4), tmp_path),
        CachedEmbedder(HashingEmbedder(6), tmp_path),
    )
    assert small.embed(["same"]).shape == (1, 4)
    assert large.embed(["same"]).shape == (1, 6) and large.misses == 1


def test_cache_needs_token_embedder_for_tokens(tmp_path):
    class SentenceOnly:
        name, dim = "sentence-only", 2

        def embed(self, texts):
            return np.ones((len(texts), 2), dtype=np.float32)

    with pytest.raises(EmbedError, match="has no token embeddings"):
        CachedEmbedder(SentenceOnly(), tmp_path).embed_tokens(["x"])


@settings(max_examples=40, deadline=None)
@given(st.lists(st.text(max_size=20), max_size=8), st.lists(st.text(max_size=20), max_size=8))
def test_cache_is_transparent(first, second):
    inner = HashingEmbedder(8)
    with tempfile.TemporaryDirectory() as folder:
        cached = CachedEmbedder(inner, folder)
        assert np.array_equal(cached.embed(first), inner.embed(first))
        reopened = CachedEmbedder(inner, folder)
        both = first + second
        assert np.array_equal(reopened.embed(both), inner.embed(both))
        assert reopened.misses == len(set(second) - set(first))
        tokens = reopened.embed_tokens(both)
        direct = inner.embed_tokens(both)
        assert tokens.tokens == direct.tokens
        assert np.array_equal(tokens.vectors, direct.vectors)


# --------------------------------------------------------------------- hashing
def test_hashing_embedder():
    a, b = HashingEmbedder(32), HashingEmbedder(32)
    texts = ["red flag then blue flag", "blue flag then red flag", "", "Red FLAG"]
    vectors = a.embed(texts)
    assert np.array_equal(vectors, b.embed(texts)) and vectors.dtype == np.float32
    assert 0.5 < cosine(vectors[0], vectors[1]) < 0.999  # same words, different order
    assert not vectors[2].any()
    tokens = a.embed_tokens(texts)
    assert tokens.tokens[3] == ("red", "flag") and tokens.lengths.tolist() == [5, 5, 0, 2]
    assert isinstance(a, Embedder) and a.name == "hashing-32"
    with pytest.raises(ValueError, match="dim"):
        HashingEmbedder(0)
