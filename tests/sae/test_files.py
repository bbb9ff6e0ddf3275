"""SAE files: our SAELens folders, SAELens folders written by sae_lens, dictionary_learning folders."""

import json

import pytest
import torch

from eventsae.sae import BatchTopKSAE, SAEFormatError, load_sae, save_saelens

SITE = "expert.blocks.2.hook_resid_post"


def random_sae(d: int = 24, m: int = 96, k: int = 6, seed: int = 0) -> BatchTopKSAE:
    g = torch.Generator().manual_seed(seed)
    sae = BatchTopKSAE(d, m, k, metadata={"site": SITE, "policy": "flow-vla", "n_train_rows": 123})
    with torch.no_grad():
        sae.W_enc.copy_(torch.randn(d, m, generator=g))
        sae.b_enc.copy_(0.3 * torch.randn(m, generator=g))
        sae.W_dec.copy_(torch.nn.functional.normalize(torch.randn(m, d, generator=g), dim=1))
        sae.b_dec.copy_(torch.randn(d, generator=g))
        sae.threshold.fill_(2.0)
    return sae


def test_encode_is_per_example_jumprelu_and_checks_shapes():
    sae = random_sae()
    x = torch.randn(7, 3, 24)
    z = sae.encode(x)
    pre = (x - sae.b_dec) @ sae.W_enc + sae.b_enc
    assert z.shape == (7, 3, 96)
    torch.testing.assert_close(z, torch.where(pre > 2.0, pre, torch.zeros_like(pre)))
    torch.testing.assert_close(sae.encode(x[2, 1]), z[2, 1])  # per example: no dependence on the batch
    torch.testing.assert_close(sae.decode(z), z @ sae.W_dec + sae.b_dec)
    with pytest.raises(ValueError, match=r"expert.blocks.2.hook_resid_post takes inputs \[..., 24\]"):
        sae.encode(torch.randn(5, 25))


def test_saelens_folder_roundtrip(tmp_path):
    sae = random_sae()
    save_saelens(sae, tmp_path / "s")
    cfg = json.loads((tmp_path / "s" / "cfg.json").read_text())
    assert cfg["architecture"] == "jumprelu" and cfg["metadata"]["hook_name"] == SITE
    back = load_sae(tmp_path / "s")
    assert (back.d_in, back.d_sae, back.k, back.site) == (24, 96, 6, SITE)
    assert back.metadata["policy"] == "flow-vla" and back.metadata["n_train_rows"] == 123
    x = torch.randn(50, 24)
    torch.testing.assert_close(back.encode(x), sae.encode(x), rtol=0, atol=0)
    assert not list((tmp_path / "s").glob("*.tmp"))
    with pytest.raises(SAEFormatError, match="is an SAE for site"):
        load_sae(tmp_path / "s", site="backbone.blocks.0.hook_resid_post")


def test_sae_lens_reads_our_folder_and_reproduces_encode_decode(tmp_path):
    sae_lens = pytest.importorskip("sae_lens")
    sae = random_sae()
    save_saelens(sae, tmp_path / "s")
    theirs = sae_lens.SAE.load_from_disk(str(tmp_path / "s"))
    assert theirs.cfg.metadata.hook_name == SITE
    x = torch.randn(64, 24) * 2
    z = sae.encode(x)
    assert (z > 0).any()
    with torch.no_grad():
        torch.testing.assert_close(theirs.encode(x), z, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(theirs.decode(z), sae.decode(z), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("arch", ["jumprelu", "standard", "topk"])
def test_we_read_folders_written_by_sae_lens(tmp_path, arch):
    sae_lens = pytest.importorskip("sae_lens")
    from sae_lens import JumpReLUSAE, JumpReLUSAEConfig, StandardSAE, StandardSAEConfig, TopKSAE, TopKSAEConfig

    cls, cfg_cls, extra = {"jumprelu": (JumpReLUSAE, JumpReLUSAEConfig, {}), "standard": (StandardSAE, StandardSAEConfig, {}),
                           "topk": (TopKSAE, TopKSAEConfig, {"k": 5})}[arch]
    torch.manual_seed(0)
    theirs = cls(cfg_cls(d_in=16, d_sae=40, metadata=sae_lens.saes.sae.SAEMetadata(hook_name=SITE), **extra))
    with torch.no_grad():
        for p in theirs.parameters():
            p.copy_(torch.randn_like(p))
        if arch == "jumprelu":
            theirs.threshold.copy_(torch.rand(40) * 2)
    theirs.save_model(tmp_path / arch)
    ours = load_sae(tmp_path / arch)
    assert ours.site == SITE and ours.d_in == 16 and ours.d_sae == 40
    x = torch.randn(32, 16)
    with torch.no_grad():
        torch.testing.assert_close(ours.encode(x), theirs.encode(x), rtol=1e-5, atol=1e-5)
        z = ours.encode(x)
        torch.testing.assert_close(ours.decode(z), theirs.decode(z), rtol=1e-5, atol=1e-5)


def write_dictionary_learning(folder, d=20, m=64, k=5, threshold=0.7, seed=0, **trainer_extra):
    """A folder in dictionary_learning's documented BatchTopK layout (written without that package)."""
    g = torch.Generator().manual_seed(seed)
    sd = {"encoder.weight": torch.randn(m, d, generator=g), "encoder.bias": torch.randn(m, generator=g) * 0.1,
          "decoder.weight": torch.nn.functional.normalize(torch.randn(m, d, generator=g), dim=1).T.contiguous(),
          "b_dec": torch.randn(d, generator=g), "k": torch.tensor(k, dtype=torch.int), "threshold": torch.tensor(threshold)}
    folder.mkdir(parents=True)
    torch.save(sd, folder / "ae.pt")
    trainer = {"trainer_class": "BatchTopKTrainer", "dict_class": "BatchTopKSAE", "activation_dim": d, "dict_size": m, "k": k,
               "lm_name": "openvla-7b", "layer": 31, "submodule_name": "resid_post_layer_31", **trainer_extra}
    (folder / "config.json").write_text(json.dumps({"trainer": trainer}))
    return sd


def test_dictionary_learning_folder_matches_its_encode_decode(tmp_path):
    sd = write_dictionary_learning(tmp_path / "dl")
    sae = load_sae(tmp_path / "dl" / "ae.pt", site="backbone.blocks.31.hook_resid_post")
    assert (sae.d_in, sae.d_sae, sae.k) == (20, 64, 5)
    assert sae.metadata["format"] == "dictionary_learning" and sae.metadata["policy"] == "openvla-7b"
    x = torch.randn(40, 20) * 3
    # dictionary_learning's BatchTopKSAE.encode(use_threshold=True) and decode, written out
    post = torch.relu((x - sd["b_dec"]) @ sd["encoder.weight"].T + sd["encoder.bias"])
    f = post * (post > sd["threshold"])
    assert (f > 0).any()
    torch.testing.assert_close(sae.encode(x), f)
    torch.testing.assert_close(sae.decode(f), f @ sd["decoder.weight"].T + sd["b_dec"])
    torch.testing.assert_close(sae.W_dec, sd["decoder.weight"].T)


def test_dictionary_learning_bad_folders(tmp_path):
    write_dictionary_learning(tmp_path / "neg", threshold=-1.0)
    with pytest.raises(SAEFormatError, match="no inference threshold"):
        load_sae(tmp_path / "neg")
    write_dictionary_learning(tmp_path / "mismatch", dict_size=999)
    with pytest.raises(SAEFormatError, match="dict_size=999"):
        load_sae(tmp_path / "mismatch")
    write_dictionary_learning(tmp_path / "broken")
    (tmp_path / "broken" / "ae.pt").write_bytes(b"not a pickle")
    with pytest.raises(SAEFormatError, match="ae.pt cannot be read"):
        load_sae(tmp_path / "broken")


def test_not_an_sae_folder_and_damaged_saelens_files(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(SAEFormatError, match="is not an SAE folder"):
        load_sae(tmp_path / "empty")
    with pytest.raises(SAEFormatError, match="does not exist"):
        load_sae(tmp_path / "nowhere")
    save_saelens(random_sae(), tmp_path / "s")
    (tmp_path / "s" / "sae_weights.safetensors").write_bytes(b"\x00" * 10)
    with pytest.raises(SAEFormatError, match="sae_weights.safetensors cannot be read"):
        load_sae(tmp_path / "s")
    save_saelens(random_sae(), tmp_path / "t")
    cfg = json.loads((tmp_path / "t" / "cfg.json").read_text())
    cfg["d_sae"] = 95
    (tmp_path / "t" / "cfg.json").write_text(json.dumps(cfg))
    with pytest.raises(SAEFormatError, match=r"W_enc has shape \(24, 96\), expected \(24, 95\)"):
        load_sae(tmp_path / "t")
