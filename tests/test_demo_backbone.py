"""DeMo backbone: sizes, DeMo checkpoint names, outputs, loss, and masking equals truncation."""

from __future__ import annotations

import math
from dataclasses import replace as dataclasses_replace

import pytest
import torch
from helpers_batch import (
    OUTPUT_FIELDS,
    assert_outputs_close,
    check_lane_encoding_reuse,
    check_masking_equals_truncation,
    random_batch,
    select_samples,
    slice_history,
)

from lengthbench.backbones import CONFIGS, DeMo, build_demo, load_demo_state_dict
from lengthbench.backbones.base import DecoderOutput
from lengthbench.backbones.layers.mamba import Mamba

LENGTHS = (10, 20, 30, 40, 50)


# ---------------------------------------------------------------- DeMo's official state-dict layout
def _linear(prefix, out_dim, in_dim, bias=True):
    keys = {f"{prefix}.weight": (out_dim, in_dim)}
    if bias:
        keys[f"{prefix}.bias"] = (out_dim,)
    return keys


def _mlp(prefix, dims):
    return {**_linear(f"{prefix}.0", dims[1], dims[0]), **_linear(f"{prefix}.2", dims[2], dims[1])}


def _attention_block(prefix, d=128):
    return {
        f"{prefix}.norm1.weight": (d,), f"{prefix}.norm1.bias": (d,),
        f"{prefix}.attn.in_proj_weight": (3 * d, d), f"{prefix}.attn.in_proj_bias": (3 * d,),
        **_linear(f"{prefix}.attn.out_proj", d, d),
        f"{prefix}.norm2.weight": (d,), f"{prefix}.norm2.bias": (d,),
        **_linear(f"{prefix}.mlp.fc1", 4 * d, d), **_linear(f"{prefix}.mlp.fc2", d, 4 * d),
    }


def _mamba_block(prefix, bimamba, d=128):
    e, keys = 2 * d, {}
    for sfx in ("", "_b") if bimamba else ("",):
        keys.update({
            f"{prefix}.mixer.conv1d{sfx}.weight": (e, 1, 4), f"{prefix}.mixer.conv1d{sfx}.bias": (e,),
            f"{prefix}.mixer.x_proj{sfx}.weight": (8 + 32, e), **_linear(f"{prefix}.mixer.dt_proj{sfx}", e, 8),
            f"{prefix}.mixer.{'A_log' if not sfx else 'A_b_log'}": (e, 16), f"{prefix}.mixer.D{sfx}": (e,),
        })
    keys.update({f"{prefix}.mixer.in_proj.weight": (2 * e, d), f"{prefix}.mixer.out_proj.weight": (d, e),
                 f"{prefix}.norm.weight": (d,)})
    return keys


def _batch_norm(prefix, c):
    return {f"{prefix}.weight": (c,), f"{prefix}.bias": (c,), f"{prefix}.running_mean": (c,),
            f"{prefix}.running_var": (c,), f"{prefix}.num_batches_tracked": ()}


def demo_official_shapes() -> dict[str, tuple[int, ...]]:
    """Key → shape of fudan-zvg/DeMo ``ModelForecast`` (main, embed_dim 128, 60 future steps),
    written out from DeMo's module definitions (model_forecast.py, time_decoder.py,
    transformer_blocks.py, lane_embedding.py, vim_mamba.py)."""
    keys: dict[str, tuple[int, ...]] = {}
    keys.update(_mlp("hist_embed_mlp", (4, 64, 128)))
    for i in range(4):
        keys.update(_mamba_block(f"hist_embed_mamba.{i}", bimamba=False))
    keys["norm_f.weight"] = (128,)
    keys.update({"lane_embed.first_conv.0.weight": (128, 3, 1), "lane_embed.first_conv.0.bias": (128,),
                 **_batch_norm("lane_embed.first_conv.1", 128),
                 "lane_embed.first_conv.3.weight": (256, 128, 1), "lane_embed.first_conv.3.bias": (256,),
                 "lane_embed.second_conv.0.weight": (256, 512, 1), "lane_embed.second_conv.0.bias": (256,),
                 **_batch_norm("lane_embed.second_conv.1", 256),
                 "lane_embed.second_conv.3.weight": (128, 256, 1), "lane_embed.second_conv.3.bias": (128,)})
    keys.update(_mlp("pos_embed", (4, 128, 128)))
    for i in range(5):
        keys.update(_attention_block(f"blocks.{i}"))
    keys.update({"norm.weight": (128,), "norm.bias": (128,), "actor_type_embed": (4, 128), "lane_type_embed": (3, 128)})
    keys.update(_mlp("dense_predictor", (128, 256, 120)))
    keys.update(_mlp("time_embedding_mlp", (1, 64, 128)))
    td = "time_decoder"
    for name, count in (("cross_block_time", 2), ("self_block_mode", 3), ("cross_block_mode", 3),
                        ("self_block_dense", 3), ("cross_block_dense", 3), ("self_block_different_mode", 3)):
        for i in range(count):
            keys.update(_attention_block(f"{td}.{name}.{i}"))
    for name in ("timequery_embed_mamba", "dense_embed_mamba"):
        for i in range(2):
            keys.update(_mamba_block(f"{td}.{name}.{i}", bimamba=True))
    keys.update({f"{td}.timequery_norm_f.weight": (128,), f"{td}.dense_norm_f.weight": (128,)})
    keys.update({**_linear(f"{td}.dense_predict.0", 256, 128), f"{td}.dense_predict.2.weight": (256,),
                 f"{td}.dense_predict.2.bias": (256,), **_linear(f"{td}.dense_predict.3", 128, 256),
                 **_linear(f"{td}.dense_predict.5", 64, 128), **_linear(f"{td}.dense_predict.7", 2, 64)})
    keys.update({f"{td}.multi_modal_query_embedding.weight": (6, 128), f"{td}.modal": (6,)})
    keys.update({**_mlp(f"{td}.predictor.gaussian", (128, 256, 120)), **_mlp(f"{td}.predictor.score", (128, 64, 1)),
                 **_mlp(f"{td}.predictor.scale", (128, 256, 120))})
    keys.update({**_mlp(f"{td}.predictor_dense.gaussian", (128, 64, 2)),
                 **_mlp(f"{td}.predictor_dense.score", (128, 64, 1)),
                 **_mlp(f"{td}.predictor_dense.scale", (128, 64, 2))})
    return keys


def fake_demo_checkpoint(seed: int = 0) -> dict[str, torch.Tensor]:
    """A Lightning-style state dict (``net.`` prefix) with DeMo's keys and random values."""
    g = torch.Generator().manual_seed(seed)
    state = {}
    for key, shape in demo_official_shapes().items():
        if key.endswith("num_batches_tracked"):
            state[f"net.{key}"] = torch.tensor(7)
        elif key.endswith("modal"):
            state[f"net.{key}"] = torch.arange(6)
        elif key.endswith("running_var"):
            state[f"net.{key}"] = torch.rand(shape, generator=g) + 0.5
        else:
            state[f"net.{key}"] = 0.05 * torch.randn(shape, generator=g)
    state["optimizer_junk"] = torch.zeros(1)  # non-``net.`` entries of a Lightning checkpoint are ignored
    return state


@pytest.fixture(scope="module")
def paper_model() -> DeMo:
    torch.manual_seed(0)
    return build_demo("paper").eval()


def test_paper_size_matches_demo(paper_model):
    assert sum(p.numel() for p in paper_model.parameters()) == 5_902_448
    assert sum(p.numel() for p in paper_model.time_decoder.parameters()) == 4_146_744
    assert sum(p.numel() for p in paper_model.encoder.lane_embed.parameters()) == 198_528


def test_state_dict_keys_and_shapes_equal_demo(paper_model):
    ours = {k: tuple(v.shape) for k, v in paper_model.state_dict().items()}
    assert ours == demo_official_shapes()


def test_official_checkpoint_loads_strictly(paper_model):
    state = fake_demo_checkpoint()
    bare = {k[len("net."):]: v for k, v in state.items() if k.startswith("net.")}
    model = build_demo("paper")
    model.load_state_dict(bare, strict=True)
    result = load_demo_state_dict(model, state)
    assert not result.missing_keys and not result.unexpected_keys
    torch.testing.assert_close(model.encoder.blocks[0].norm1.weight, bare["blocks.0.norm1.weight"])


def _nested_keys(state: dict, model: DeMo) -> dict:
    """``state`` with the encoder's keys under the module path (``encoder.…``)."""
    encoder = model.encoder
    heads = {n for n, _ in encoder.named_children()} | {n for n, _ in encoder.named_parameters(recurse=False)}
    return {(f"encoder.{k}" if k.split(".", 1)[0] in heads else k): v for k, v in state.items()}


def test_state_dict_names_are_demos_whatever_the_module_path():
    """The encoder is a submodule (``encoder``), but state dicts keep DeMo's flat names, in order, so
    checkpoints written before the split load; keys under the module path load too, also nested."""
    torch.manual_seed(0)
    source = build_demo("small", norm_lengths=LENGTHS).eval()
    state = source.state_dict()
    assert "norm_f.weight" in state and not any(k.startswith("encoder.") for k in state)
    assert next(iter(state)) == "actor_type_embed"  # the encoder's keys first, as DeMo's model writes them
    assert [n for n, _ in source.named_parameters()][0] == "encoder.actor_type_embed"
    batch = random_batch(batch_size=2, seed=4)
    lengths = torch.tensor([10, 50])
    with torch.no_grad():
        reference = source(batch, lengths).traj
    for variant in (state, _nested_keys(state, source)):
        torch.manual_seed(1)
        target = build_demo("small", norm_lengths=LENGTHS).eval()
        result = target.load_state_dict(variant, strict=True)
        assert not result.missing_keys and not result.unexpected_keys
        with torch.no_grad():
            assert torch.equal(target(batch, lengths).traj, reference)
    parent = torch.nn.ModuleDict({"backbone": source})  # inside a method's module: same names under the prefix
    nested = parent.state_dict()
    assert set(nested) == {f"backbone.{k}" for k in state}
    torch.manual_seed(2)
    again = torch.nn.ModuleDict({"backbone": build_demo("small", norm_lengths=LENGTHS).eval()})
    again.load_state_dict(nested, strict=True)
    with torch.no_grad():
        assert torch.equal(again["backbone"](batch, lengths).traj, reference)


def test_checkpoint_spreads_over_length_norms_and_matches_shared_model():
    state = fake_demo_checkpoint(seed=1)
    shared, specific = build_demo("paper").eval(), build_demo("paper", norm_lengths=LENGTHS).eval()
    load_demo_state_dict(shared, state)
    load_demo_state_dict(specific, state)
    assert specific.encoder.norm_f.weight.shape == (5, 128)
    batch = random_batch(batch_size=2, seed=3)
    lengths = torch.tensor([50, 13])
    with torch.no_grad():
        a, b = shared(batch, lengths), specific(batch, lengths)
    torch.testing.assert_close(a.traj, b.traj, atol=1e-5, rtol=1e-5)


@pytest.fixture(scope="module")
def small_model() -> DeMo:
    torch.manual_seed(0)
    return build_demo("small", norm_lengths=LENGTHS).eval()


def test_output_shapes_and_attention(small_model):
    batch = random_batch()
    with torch.no_grad():
        out = small_model(batch, 30, return_attention=True)
    assert isinstance(out, DecoderOutput)
    assert out.traj.shape == out.mode_traj.shape == out.scale.shape == out.mode_scale.shape == (3, 6, 60, 2)
    assert out.logits.shape == out.mode_logits.shape == (3, 6)
    assert out.dense_traj.shape == (3, 60, 2) and out.others_traj.shape == (3, 7, 60, 2)
    assert (out.scale > 0).all() and torch.allclose(out.prob.sum(-1), torch.ones(3))
    cfg, scene = small_model.config, 8 + 12
    queries = [60] * cfg.state_cross + [6] * cfg.mode_cross + [360] * cfg.hybrid_cross
    assert [tuple(a.shape) for a in out.attention] == [(3, cfg.num_heads, q, scene) for q in queries]
    assert small_model(batch, 30).attention is None


def test_encoding_fields(small_model):
    batch = random_batch()
    with torch.no_grad():
        enc = small_model.encode(batch, torch.tensor([50, 5, 1]))
    assert enc.agent_tokens.shape == (3, 8, 64) and enc.lane_tokens.shape == (3, 12, 64)
    assert enc.focal.shape == (3, 64) and enc.obs_len.tolist() == [50, 5, 1]
    assert enc.agent_mask[:, 0].all() and not enc.agent_mask[:, -1].any()  # focal real, last slot padding
    assert not enc.lane_mask[:, -2:].any()


def test_loss_terms_and_backward():
    torch.manual_seed(0)
    model = build_demo("small", t_fut=60).train()
    batch = random_batch()
    terms = model.loss(batch, model(batch, torch.tensor([50, 20, 10])))
    assert set(terms) == {"dense_reg", "mode_reg", "mode_cls", "final_reg", "final_cls", "others_reg",
                          "mode_laplace", "final_laplace", "total", "final_nll"}
    assert all(torch.isfinite(v) for v in terms.values())
    torch.testing.assert_close(terms["total"], sum(v for k, v in terms.items() if k not in ("total", "final_nll")))
    assert not terms["final_nll"].requires_grad  # a diagnostic for LaKD's gate, outside the total
    terms["total"].backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None]
    assert not missing


def test_other_agents_without_targets_do_not_count():
    torch.manual_seed(0)
    model = build_demo("small").eval()
    batch = random_batch()
    with torch.no_grad():
        out = model(batch, 50)
        base = model.loss(batch, out)["others_reg"]
        out.others_traj[:, -1] += 1e3  # padding slot: no target
        assert model.loss(batch, out)["others_reg"] == base


def test_other_agents_of_type_other_are_not_supervised():
    """DeMo's target_mask drops the combined type 3 ("other": static, background, …) from others_reg."""
    from lengthbench.data.sample import AGENT_TYPE_IDS

    torch.manual_seed(0)
    model = build_demo("small").eval()
    batch = random_batch()
    batch["agent_type"][:] = AGENT_TYPE_IDS["vehicle"]
    batch["agent_type"][:, 4] = AGENT_TYPE_IDS["static"]
    batch["agent_type"][:, 5] = AGENT_TYPE_IDS["riderless_bicycle"]
    vehicles = dict(batch, agent_type=torch.zeros_like(batch["agent_type"]))
    with torch.no_grad():
        out = model(batch, 50)
        base, base_vehicles = model.loss(batch, out)["others_reg"], model.loss(vehicles, out)["others_reg"]
        out.others_traj[:, 3:5] += 1e3  # slots 4, 5 (others index 3, 4): type "other" in `batch`
        assert model.loss(batch, out)["others_reg"] == base
        assert model.loss(vehicles, out)["others_reg"] > base_vehicles + 1.0  # as vehicles they count
        out.others_traj[:, 0] += 1e3  # slot 1, a vehicle: supervised
        assert model.loss(batch, out)["others_reg"] > base + 1.0
    # A focal agent of type "other" keeps its own terms: the filter is for the other agents only.
    focal_other = dict(batch, agent_type=batch["agent_type"].clone())
    focal_other["agent_type"][:, 0] = AGENT_TYPE_IDS["unknown"]
    with torch.no_grad():
        out = model(batch, 50)
        a, b = model.loss(batch, out), model.loss(focal_other, out)
    for key in ("dense_reg", "mode_reg", "final_reg", "final_laplace", "others_reg"):
        torch.testing.assert_close(a[key], b[key])


def test_final_nll_is_final_laplace_without_its_soft_cross_entropy():
    """A perfect best mode with scale 0.25: NLL = ln 0.5 < 0, but DeMo's final_laplace adds 0.5 × the
    soft cross-entropy (ln 6 for uniform logits and identical modes) and stays positive."""
    torch.manual_seed(0)
    model = build_demo("small", t_fut=4).eval()
    batch = random_batch(t_fut=4)
    target = batch["agent_fut_pos"][:, 0]
    traj = target[:, None].expand(-1, 6, -1, -1).clone()
    scale = torch.full_like(traj, 0.25)
    out = DecoderOutput(traj=traj, logits=torch.zeros(3, 6), scale=scale, mode_traj=traj, mode_logits=torch.zeros(3, 6),
                        mode_scale=scale, dense_traj=target, others_traj=torch.zeros(3, 7, 4, 2))
    terms = model.loss(batch, out)
    assert float(terms["final_nll"]) == pytest.approx(math.log(0.5), abs=1e-6)
    assert float(terms["final_laplace"]) == pytest.approx(math.log(0.5) + 0.5 * math.log(6), abs=1e-5)


def test_lane_encoding_can_be_reused(small_model):
    check_lane_encoding_reuse(small_model)


@pytest.mark.parametrize("obs_len", [1, 2, 3, 7, 10, 24, 49, 50])
def test_masking_equals_truncation(small_model, obs_len):
    check_masking_equals_truncation(small_model, obs_len)


@pytest.mark.parametrize("grouped", [True, False], ids=["one-pass-per-length", "one-masked-pass"])
def test_mixed_length_batch_equals_separate_forwards(small_model, monkeypatch, grouped):
    if not grouped:  # more distinct lengths than groups: the single masked pass over the longest window
        monkeypatch.setattr(small_model.encoder, "MAX_LENGTH_GROUPS", 1)
    batch = random_batch(seed=11)
    lengths = torch.tensor([3, 50, 18])
    with torch.no_grad():
        mixed = small_model(batch, lengths)
        for i, length in enumerate(lengths.tolist()):
            alone = small_model(slice_history(select_samples(batch, [i]), length), length)
            for name in OUTPUT_FIELDS:
                torch.testing.assert_close(getattr(mixed, name)[i:i + 1], getattr(alone, name), atol=1e-5,
                                           rtol=1e-5, msg=name)


@pytest.mark.slow
@pytest.mark.parametrize("obs_len", [1, 5, 10, 17, 30, 41, 50])
def test_masking_equals_truncation_paper_size(paper_model, obs_len):
    batch = random_batch(seed=100 + obs_len)
    with torch.no_grad():
        assert_outputs_close(paper_model(batch, obs_len), paper_model(slice_history(batch, obs_len), obs_len))
        lengths = torch.tensor([obs_len, 50, max(1, obs_len // 2)])
        mixed = paper_model(batch, lengths)
        for i, length in enumerate(lengths.tolist()):
            alone = paper_model(slice_history(select_samples(batch, [i]), length), length)
            torch.testing.assert_close(mixed.traj[i:i + 1], alone.traj, atol=1e-5, rtol=1e-5)


def test_paper_size_mixed_lengths_quick(paper_model):
    batch = random_batch(seed=5)
    lengths = torch.tensor([2, 50, 31])
    with torch.no_grad():
        mixed = paper_model(batch, lengths)
        alone = paper_model(slice_history(select_samples(batch, [0]), 2), 2)
    torch.testing.assert_close(mixed.traj[:1], alone.traj, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(mixed.logits[:1], alone.logits, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("bad", [0, 51, torch.tensor([1, 2]), 2.5], ids=["zero", "too-long", "wrong-size", "float"])
def test_impossible_lengths_are_refused(small_model, bad):
    with pytest.raises(ValueError):
        small_model.encode(random_batch(), bad)


def test_registered_as_demo():
    from lengthbench.core.registry import BACKBONES

    factory = BACKBONES.get("demo")
    assert factory is build_demo
    model = factory(CONFIGS["small"], t_fut=30, norm_lengths=(5, 10, 15, 20))
    assert model.t_fut == 30 and model.config.norm_lengths == (5, 10, 15, 20)
    with pytest.raises(ValueError, match="unknown DeMo size"):
        build_demo("huge")


def _mixers(model):
    return [m for m in model.modules() if isinstance(m, Mamba)]


def test_default_ssm_init_is_demos_blanket_xavier_init():
    """DeMo's initialize_weights: every Linear Xavier-uniform with zero bias, dt_proj included, in the
    encoder and the decoder; A_log = log(1..S) and D = 1 stay Mamba's."""
    assert CONFIGS["paper"].ssm_init == "demo" and CONFIGS["small"].ssm_init == "demo"
    torch.manual_seed(0)
    model = build_demo("small")
    mixers = _mixers(model)
    agent_blocks = model.encoder.hist_embed_mamba
    assert any(m is agent_blocks[0].mixer for m in mixers) and len(mixers) > len(agent_blocks)
    assert any(m.bimamba for m in mixers)  # the decoder's bidirectional blocks: dt_proj_b too
    for mixer in mixers:
        mixer.requires_grad_(False)
        for dt_proj in [mixer.dt_proj] + ([mixer.dt_proj_b] if mixer.bimamba else []):
            assert torch.count_nonzero(dt_proj.bias) == 0  # Δ ≈ softplus(0) = 0.69 at init: short memory
            fan_out, fan_in = dt_proj.weight.shape
            bound = math.sqrt(6.0 / (fan_in + fan_out))
            assert float(dt_proj.weight.abs().max()) <= bound
            assert float(dt_proj.weight.abs().max()) > 0.8 * bound  # Xavier's range, not Mamba's U(±rank^-½)
            assert bound < 0.8 * mixer.dt_rank ** -0.5
        states = mixer.A_log.shape[1]
        torch.testing.assert_close(mixer.A_log, torch.log(torch.arange(1, states + 1.0)).expand_as(mixer.A_log))
        assert bool((mixer.D == 1).all())


def test_mamba_ssm_init_restores_mambas_delta_init():
    torch.manual_seed(0)
    model = build_demo(dataclasses_replace(CONFIGS["small"], ssm_init="mamba"))
    for mixer in _mixers(model):
        mixer.requires_grad_(False)
        for dt_proj in [mixer.dt_proj] + ([mixer.dt_proj_b] if mixer.bimamba else []):
            dt = torch.nn.functional.softplus(dt_proj.bias)
            assert 1e-4 - 1e-7 <= dt.min() and dt.max() <= 0.1 + 1e-6  # log-uniform in [1e-3, 0.1]: long memory
            assert float(dt_proj.weight.abs().max()) <= mixer.dt_rank ** -0.5
    with pytest.raises(ValueError, match="ssm_init"):
        dataclasses_replace(CONFIGS["small"], ssm_init="xavier")


def test_steps_per_query_at_its_default_leaves_the_config_hash_alone() -> None:
    """A field added later is left out of the hashed model config at the value that reproduces the
    earlier records (DeMo's sizes), and kept where it differs (``compact``)."""
    from lengthbench.core.config import RunConfig
    from lengthbench.engine.runner import build_method, model_configs

    for preset, present in (("quick", False), ("paper", False), ("bench", True)):
        method = build_method(RunConfig.parse(method="ori", dataset="sim-av2", preset=preset))[0]
        assert ("steps_per_query" in model_configs(method)["backbone"]) is present, preset


def test_the_compact_sizes_of_the_bench_preset_build_and_predict(one_thread) -> None:
    """``compact`` (the bench preset's size): DeMo 49,112 parameters, HiVT too; both predict 6 modes."""
    from helpers_batch import random_batch

    from lengthbench.backbones import build_demo, build_hivt

    batch = random_batch(batch_size=2, agents=4, lanes=3, points=20, t_hist=50, t_fut=60, seed=1)
    demo, hivt = build_demo("compact", t_fut=60).eval(), build_hivt("compact", t_fut=60).eval()
    assert sum(p.numel() for p in demo.parameters()) == 49_112
    with torch.no_grad():
        for model in (demo, hivt):
            assert model(batch, 20).traj.shape == (2, 6, 60, 2)


def test_steps_per_query_gives_one_state_query_per_s_future_steps(one_thread) -> None:
    """With ``steps_per_query`` s the decoder has T/s state queries (timed at their last step) and
    K·T/s hybrid tokens, and still predicts every one of the T steps; s must divide T; DeMo's own
    sizes keep one query per step (``paper`` still has DeMo's 5,902,448 parameters)."""
    from helpers_batch import random_batch

    from lengthbench.backbones import build_demo

    batch = random_batch(batch_size=2, agents=4, lanes=3, points=20, t_hist=50, t_fut=60, seed=1)
    assert CONFIGS["paper"].steps_per_query == CONFIGS["small"].steps_per_query == 1
    assert sum(p.numel() for p in build_demo("paper").parameters()) == 5_902_448
    seen = {}
    for stride in (1, 5):
        model = build_demo(dataclasses_replace(CONFIGS["compact"], steps_per_query=stride), t_fut=60).eval()
        model.time_decoder.self_block_dense[0].register_forward_hook(
            lambda module, args, out, s=stride: seen.__setitem__(s, out.shape[1]))
        with torch.no_grad():
            out = model(batch, 20)
        assert out.traj.shape == out.scale.shape == out.mode_traj.shape == (2, 6, 60, 2)
        assert out.dense_traj.shape == (2, 60, 2) and torch.isfinite(out.traj).all()
        # the 5 steps of one query come from one token: they differ (one output per step, not a copy)
        assert not torch.allclose(out.traj[:, :, 0], out.traj[:, :, 1])
    assert seen == {1: 6 * 60, 5: 6 * 12}
    # hybrid token q of a mode gives exactly that mode's steps q·s … q·s+s−1, in order
    model = build_demo(CONFIGS["compact"], t_fut=60).eval()
    query, stride = 3, CONFIGS["compact"].steps_per_query

    def nudge(module, args):
        tokens = args[0].clone()
        tokens[:, :, query] += 1.0
        return (tokens,)

    with torch.no_grad():
        base = model(batch, 20)
        handle = model.time_decoder.predictor_dense.register_forward_pre_hook(nudge)
        nudged = model(batch, 20)
        handle.remove()
    changed = (nudged.traj != base.traj).any(dim=-1).any(dim=(0, 1))  # [T]
    assert changed.nonzero().squeeze(-1).tolist() == list(range(query * stride, query * stride + stride))
    with pytest.raises(ValueError, match="steps_per_query=7 must divide t_fut=60"):
        build_demo(dataclasses_replace(CONFIGS["compact"], steps_per_query=7), t_fut=60)
