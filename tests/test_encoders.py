"""Text encoders for real: the bundled MiniLM, a tiny random CLIP saved to disk, an embedding table."""

from __future__ import annotations

import json

import numpy as np
import pytest

from backend import LSMError
from backend.encoders import (CACHE, check_compatible, embed_texts, get_encoder, resolve_encoder)
from backend.labels import get_templates


def test_minilm_semantics(minilm):
    v = minilm.encode(["couch", "sofa", "toilet"])
    assert v.shape == (3, 384) and v.dtype == np.float32
    assert np.allclose(np.linalg.norm(v, axis=1), 1, atol=1e-5)
    assert v[0] @ v[1] > v[0] @ v[2] + 0.1
    assert get_encoder("minilm") is minilm  # built once


def test_templates_average_and_cache(minilm):
    tpl = get_templates("vlmaps")
    assert len(tpl) == 63 and tpl[0] == "There is {} in the scene."
    CACHE.clear()
    got = embed_texts(minilm, ["chest_of_drawers"], "vlmaps")[0]
    raw = minilm.encode([t.format("chest of drawers") for t in tpl])  # readable form: no underscore
    expect = raw.mean(0)
    expect /= np.linalg.norm(expect)
    assert np.allclose(got, expect, atol=1e-5)
    # cached: the same object answers again without encoding
    again = embed_texts(minilm, ["chest_of_drawers"], "vlmaps")[0]
    assert np.array_equal(got, again)
    one = embed_texts(minilm, ["sofa"], "openscene")[0]
    assert np.allclose(one, minilm.encode(["a sofa in a scene"])[0], atol=1e-5)


def _tiny_clip(folder):
    """A random CLIP text model + character tokenizer saved with save_pretrained."""
    from transformers import CLIPTextConfig, CLIPTextModelWithProjection, CLIPTokenizer

    chars = [chr(c) for c in range(ord("a"), ord("z") + 1)] + [" ", "."]
    vocab = {c: i for i, c in enumerate(chars)}
    vocab.update({c + "</w>": len(chars) + i for i, c in enumerate(chars)})
    vocab["<|startoftext|>"] = len(vocab)
    vocab["<|endoftext|>"] = len(vocab)
    (folder / "vocab.json").write_text(json.dumps(vocab))
    (folder / "merges.txt").write_text("#version: 0.2\n")
    tok = CLIPTokenizer(str(folder / "vocab.json"), str(folder / "merges.txt"))
    cfg = CLIPTextConfig(vocab_size=len(vocab), hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                         num_attention_heads=2, max_position_embeddings=32, projection_dim=24,
                         bos_token_id=vocab["<|startoftext|>"], eos_token_id=vocab["<|endoftext|>"],
                         pad_token_id=vocab["<|endoftext|>"])
    CLIPTextModelWithProjection(cfg).save_pretrained(folder)
    tok.save_pretrained(folder)


def test_hf_clip_loads_offline_from_folder(tmp_path):
    _tiny_clip(tmp_path)
    enc = get_encoder(f"hf-clip:{tmp_path}")
    assert enc.dim == 24 and enc.id == f"hf-clip:{tmp_path}"
    v = enc.encode(["a sofa", "chair", "a sofa"])
    assert v.shape == (3, 24) and np.allclose(np.linalg.norm(v, axis=1), 1, atol=1e-5)
    assert np.allclose(v[0], v[2], atol=1e-6) and not np.allclose(v[0], v[1])


def test_hf_clip_bad_folder(tmp_path):
    with pytest.raises(LSMError, match="expected a local folder"):
        get_encoder(f"hf-clip:{tmp_path / 'nope'}")
    (tmp_path / "config.json").write_text("{}")
    with pytest.raises(LSMError, match="cannot load a CLIP text model"):
        get_encoder(f"hf-clip:{tmp_path}")


def test_table_round_trip(tmp_path, minilm):
    texts = np.array(["sofa", "other", "chair"])
    vec = minilm.encode(list(texts)) * 3.0
    np.savez(tmp_path / "emb.npz", texts=texts, vectors=vec)
    enc = get_encoder(f"table:{tmp_path / 'emb.npz'}")
    assert enc.id == "table:emb.npz" and enc.dim == 384
    got = enc.encode(["chair", "sofa"])
    assert np.allclose(got, minilm.encode(["chair", "sofa"]), atol=1e-5)
    with pytest.raises(LSMError, match="'toilet' is not in the embedding table table:emb.npz"):
        enc.encode(["toilet"])


def test_table_bad_files(tmp_path):
    np.savez(tmp_path / "a.npz", words=np.array(["x"]))
    with pytest.raises(LSMError, match="expected arrays 'texts' and 'vectors'"):
        get_encoder(f"table:{tmp_path / 'a.npz'}")
    np.savez(tmp_path / "b.npz", texts=np.array(["x", "y"]), vectors=np.ones((3, 4), np.float32))
    with pytest.raises(LSMError, match="vectors"):
        get_encoder(f"table:{tmp_path / 'b.npz'}")
    np.savez(tmp_path / "c.npz", texts=np.array(["x"], dtype=object), vectors=np.ones((1, 4)))
    with pytest.raises(LSMError, match="not a readable|string array"):
        get_encoder(f"table:{tmp_path / 'c.npz'}")  # object arrays need pickle: refused
    (tmp_path / "d.npz").write_bytes(b"garbage")
    with pytest.raises(LSMError, match="not a readable"):
        get_encoder(f"table:{tmp_path / 'd.npz'}")


def test_unknown_and_weightless_encoders():
    with pytest.raises(LSMError, match="unknown encoder 'bert'"):
        get_encoder("bert")
    with pytest.raises(LSMError, match="needs CLIP weights"):
        get_encoder("clip:ViT-B-32")
    with pytest.raises(LSMError, match="checkpoint file not found|open_clip is not installed"):
        get_encoder("open-clip:ViT-B-32:/nonexistent.pt")


def test_compatibility_rules(minilm, tmp_path):
    from conftest import labelled_map

    m = labelled_map(minilm, n=20)
    with pytest.raises(LSMError, match=r"384-d features from encoder 'minilm'.*'hf-clip:.*' gives 24-d"):
        _tiny_clip(tmp_path)
        resolve_encoder(m, f"hf-clip:{tmp_path}")
    np.savez(tmp_path / "t.npz", texts=np.array(["sofa"]), vectors=np.ones((1, 384), np.float32))
    with pytest.raises(LSMError, match=r"made with encoder 'minilm' but encoder 'table:t.npz' was chosen.*--force-encoder"):
        resolve_encoder(m, f"table:{tmp_path / 't.npz'}")
    enc = resolve_encoder(m, f"table:{tmp_path / 't.npz'}", force=True)
    assert enc.dim == 384
    assert resolve_encoder(m) is minilm
    check_compatible("minilm", 384, minilm)
