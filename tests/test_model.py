"""The CASE model and its baselines (case_agent.model): shapes, the waypoint embedding W and
CPV's to-do arithmetic, the assistive losses L_H / L_P, which loss parts each variant has,
and that every variant can fit one batch. Pure PyTorch on random frames, no dataset."""

from __future__ import annotations


import pytest
import torch

from case_agent.model import (FRAMES, VARIANTS, CaseModel, ModelConfig, cpv_todo, to_input,
                              waypoint_embedding)
from craft_sim import N_ACTIONS, OBS_SHAPE

EMBED, HIDDEN, B = 16, 32, 6
WITH_F = ("case_ci", "case_ci_l", "cpv_full", "cpv_goal")
ASSISTIVE = ("case_ci_l", "cpv_full", "cpv_goal")


pytestmark = pytest.mark.usefixtures("one_thread")  # see tests/conftest.py


def make_model(variant: str, seed: int = 0, **kwargs: float) -> CaseModel:
    torch.manual_seed(seed)
    return CaseModel(ModelConfig(variant=variant, embed_dim=EMBED, hidden=HIDDEN, **kwargs))


def random_frames(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (n, *OBS_SHAPE), generator=g, dtype=torch.uint8)


def random_batch(b: int = B, seed: int = 0) -> dict[str, torch.Tensor]:
    batch = {name: random_frames(b, seed * 100 + i) for i, name in enumerate(FRAMES)}
    batch["action"] = torch.randint(0, N_ACTIONS, (b,),
                                    generator=torch.Generator().manual_seed(seed))
    return batch


# --- configuration ---------------------------------------------------------------------
def test_bad_config_raises() -> None:
    with pytest.raises(ValueError, match="variant"):
        ModelConfig(variant="nope")
    with pytest.raises(ValueError, match="variant"):
        CaseModel(ModelConfig(variant="CASE"))
    for bad in ({"embed_dim": 0}, {"hidden": 0}):
        with pytest.raises(ValueError, match=">= 1"):
            ModelConfig(variant="case", **bad)
    for name in ("margin", "lambda_h", "lambda_p"):
        for value in (-1.0, float("nan")):
            with pytest.raises(ValueError, match=f"{name} must be >= 0, got"):
                ModelConfig(**{name: value})
    assert ModelConfig(margin=0.0, lambda_h=0.0, lambda_p=0.0).lambda_p == 0.0


def test_variant_properties() -> None:
    assert set(VARIANTS) == {"case", "case_ci", "case_ci_l", "cpv_full", "cpv_goal"}
    for v in VARIANTS:
        c = ModelConfig(variant=v)
        assert c.uses_current_image == (v in WITH_F)
        assert c.uses_assistive_losses == (v in ASSISTIVE)
        assert c.is_cpv == v.startswith("cpv")
        assert ModelConfig(**c.to_dict()) == c


# --- shapes ----------------------------------------------------------------------------
def test_to_input() -> None:
    frames = random_frames(3, 0)
    x = to_input(frames)
    assert x.shape == (3, 3, OBS_SHAPE[0], OBS_SHAPE[1]) and x.dtype == torch.float32
    assert torch.equal(x, frames.permute(0, 3, 1, 2).float() / 255.0)
    assert 0.0 <= float(x.min()) and float(x.max()) <= 1.0


@pytest.mark.parametrize("variant", VARIANTS)
def test_shapes(variant: str) -> None:
    model = make_model(variant)
    a, b = to_input(random_frames(B, 1)), to_input(random_frames(B, 2))
    emb = model.encode_pairs(a, b)
    assert emb.shape == (B, EMBED)
    plan = waypoint_embedding(emb, model.encode_pairs(b, a))
    assert plan.shape == (B, EMBED)
    if variant in WITH_F:
        assert model.f is not None
        assert model.f(a).shape == (B, EMBED)
        assert model.logits(plan, a).shape == (B, N_ACTIONS)
        with pytest.raises(ValueError, match="current image"):
            model.logits(plan, None)
    else:  # `case` has no current-image branch: the current frame is not used
        assert model.f is None
        assert not any(name.startswith("f.") for name in model.state_dict())
        out = model.logits(plan, None)
        assert out.shape == (B, N_ACTIONS)
        assert torch.equal(model.logits(plan, a), out)
    # g is the same CNN for any pair, shared by the current and the reference trajectory.
    # Close, not equal: a batch of 2 and one of 4 may take different CPU kernels (they do on
    # an AMD EPYC), which round differently.
    torch.testing.assert_close(model.encode_pairs(a[:2], b[:2]),
                               model.g(torch.cat([a, b], 1))[:2], rtol=1e-5, atol=1e-6)


def test_case_has_fewer_inputs_than_case_ci() -> None:
    case, case_ci = make_model("case"), make_model("case_ci")
    assert case.policy[0].in_features == EMBED
    assert case_ci.policy[0].in_features == 2 * EMBED


# --- W and CPV's to-do -----------------------------------------------------------------
def test_waypoint_embedding_and_cpv_todo_arithmetic() -> None:
    g = torch.Generator().manual_seed(0)
    x, y = torch.randn(4, EMBED, generator=g), torch.randn(4, EMBED, generator=g)
    assert torch.equal(waypoint_embedding(x, y), x - y)
    assert torch.equal(cpv_todo(x, y), x - y)
    assert torch.equal(waypoint_embedding(x, x), torch.zeros_like(x))
    assert torch.equal(cpv_todo(x, torch.zeros_like(x)), x)


@pytest.mark.parametrize("variant", ("case", "case_ci", "case_ci_l"))
def test_w_is_zero_at_the_reference_end(variant: str) -> None:
    """With U_t == R_I and U_N == R_T, W = g(U_t, U_N) - g(R_I, R_T) is exactly 0: both
    directly and inside loss() (which must feed W, not something else, to the policy)."""
    model = make_model(variant)
    batch = random_batch()
    batch["RI"], batch["RT"] = batch["Ut"].clone(), batch["UN"].clone()
    x = {k: to_input(batch[k]) for k in ("Ut", "UN", "RI", "RT")}
    g = model.encode_pairs
    w = waypoint_embedding(g(x["Ut"], x["UN"]), g(x["RI"], x["RT"]))
    assert torch.equal(w, torch.zeros(B, EMBED))
    seen = []
    logits = model.logits
    model.logits = lambda plan, current: seen.append(plan.detach()) or logits(plan, current)
    model.loss(batch)
    assert len(seen) == 1 and torch.equal(seen[0], torch.zeros(B, EMBED))
    # ... and W is not 0 when the agent is elsewhere.
    batch["Ut"] = batch["U0"]
    model.loss(batch)
    assert not torch.equal(seen[1], torch.zeros(B, EMBED))


@pytest.mark.parametrize("variant", ("cpv_full", "cpv_goal"))
def test_cpv_plan_in_loss_is_the_todo(variant: str) -> None:
    model = make_model(variant)
    batch = random_batch()
    x = {k: to_input(batch[k]) for k in FRAMES}
    g = model.encode_pairs
    want = cpv_todo(g(x["R0"], x["RT"]), g(x["U0"], x["Ut"]))
    seen = []
    logits = model.logits
    model.logits = lambda plan, current: seen.append(plan.detach()) or logits(plan, current)
    model.loss(batch)
    assert len(seen) == 1
    torch.testing.assert_close(seen[0], want, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("variant", VARIANTS)
def test_batch_logits_are_what_loss_scores(variant: str) -> None:
    """batch_logits (held-out scoring) gives per sample the logits of the variant's plan
    built by hand from g, and loss's accuracy is their argmax against the labels."""
    model = make_model(variant).eval()
    batch = random_batch()
    x = {k: to_input(batch[k]) for k in FRAMES}
    g = model.encode_pairs
    with torch.no_grad():
        if model.config.is_cpv:
            plan = cpv_todo(g(x["R0"], x["RT"]), g(x["U0"], x["Ut"]))
        else:
            plan = waypoint_embedding(g(x["Ut"], x["UN"]), g(x["RI"], x["RT"]))
        want = model.logits(plan, x["Ut"] if model.config.uses_current_image else None)
        got = model.batch_logits({k: v for k, v in batch.items() if k != "action"})
        _, parts = model.loss(batch)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    accuracy = float((got.argmax(1) == batch["action"]).float().mean())
    assert parts["accuracy"] == pytest.approx(accuracy)


@pytest.mark.parametrize("variant", VARIANTS)
def test_batch_logits_encode_only_the_plans_pairs(variant: str) -> None:
    """Scoring encodes with g the two pairs of the plan for each sample (2 B rows), not the
    assistive losses' ones that `loss` also needs (a teacher or a held-out script would
    pay for them for nothing)."""
    model = make_model(variant).eval()
    batch = random_batch()
    rows: list[int] = []
    hook = model.g.register_forward_hook(lambda _m, args, _out: rows.append(args[0].shape[0]))
    with torch.no_grad():
        model.batch_logits({k: v for k, v in batch.items() if k != "action"})
        model.loss(batch)
    hook.remove()
    assert rows[0] == 2 * B
    # loss: for CPV-FULL the per-pair (R0, RT), and for both assistive variants the others.
    assert rows[1] > rows[0] if model.config.uses_assistive_losses else rows[1] == rows[0]


# --- losses ----------------------------------------------------------------------------
@pytest.mark.parametrize("variant", VARIANTS)
def test_loss_parts_per_variant(variant: str) -> None:
    model = make_model(variant, lambda_h=0.5, lambda_p=2.0)
    total, parts = model.loss(random_batch())
    base = {"loss", "loss_a", "accuracy"}
    assert set(parts) == (base | {"loss_h", "loss_p"} if variant in ASSISTIVE else base)
    assert total.shape == () and total.requires_grad
    assert parts["loss"] == pytest.approx(float(total.detach()))
    assert 0.0 <= parts["accuracy"] <= 1.0
    want = parts["loss_a"]
    if variant in ASSISTIVE:
        want += 0.5 * parts["loss_h"] + 2.0 * parts["loss_p"]
    assert parts["loss"] == pytest.approx(want, rel=1e-5)
    # Gradients reach g, the policy and (where there is one) f.
    total.backward()
    for name, module in (("g", model.g), ("policy", model.policy), ("f", model.f)):
        if module is None:
            continue
        assert all(p.grad is not None and torch.isfinite(p.grad).all()
                   for p in module.parameters()), name
        assert any(bool(p.grad.abs().sum() > 0) for p in module.parameters()), name


@pytest.mark.parametrize("variant", VARIANTS)
def test_loss_is_loss_tensors_read_out(variant: str) -> None:
    """loss gives the very values of loss_tensors (the form torch.compile takes), as
    floats, and the same total and gradients."""
    model = make_model(variant)
    batch = random_batch()
    total, parts = model.loss(batch)
    total.backward()
    grads = [p.grad.clone() for p in model.parameters()]
    model.zero_grad()
    total_t, parts_t = model.loss_tensors(batch)
    total_t.backward()
    assert set(parts_t) == set(parts)
    assert all(v.shape == () for v in parts_t.values())
    assert {k: float(v.detach()) for k, v in parts_t.items()} == parts
    assert torch.equal(total, total_t)
    assert all(torch.equal(a, p.grad) for a, p in zip(grads, model.parameters()))


def use_encoder(model: CaseModel, enc) -> None:
    """Replace g by `enc(first, second)` wherever the model encodes pairs."""
    model.encode_pairs = enc


def additive_encoder(scale: float, seed: int = 0):
    """g(a, b) = phi(b) - phi(a) for a fixed linear phi: g(U0, Ut) + g(Ut, UN) == g(U0, UN)
    up to rounding, the relation L_H asks for."""
    gen = torch.Generator().manual_seed(seed)
    proj = torch.randn(3 * OBS_SHAPE[0] * OBS_SHAPE[1], EMBED, generator=gen) * scale

    def g(first: torch.Tensor, second: torch.Tensor) -> torch.Tensor:
        return second.flatten(1) @ proj - first.flatten(1) @ proj
    return g


@pytest.mark.parametrize("variant", ASSISTIVE)
def test_loss_h_is_zero_for_an_additive_encoder(variant: str) -> None:
    model = make_model(variant, margin=1.0)
    batch = random_batch(seed=3)
    use_encoder(model, additive_encoder(scale=1.0))
    # The negatives (other samples' g(U0, UN)) are far: the random frames differ a lot.
    x = {k: to_input(batch[k]) for k in FRAMES}
    whole = model.encode_pairs(x["U0"], x["UN"])
    assert float(torch.cdist(whole, whole.roll(1, 0)).diagonal().min()) > 10.0
    _, parts = model.loss(batch)
    assert parts["loss_h"] == 0.0
    # Not vacuous: with every distance below the margin, L_H is positive.
    use_encoder(model, additive_encoder(scale=1e-4))
    _, parts = model.loss(batch)
    assert parts["loss_h"] > 0.5


def test_triplet_losses_equal_their_formula() -> None:
    """L_H and L_P are mean(max(0, margin + d(anchor, positive) - d(anchor, negative)))
    with the next sample as negative, computed here by hand from the encoder's output."""
    model = make_model("case_ci_l", margin=5.0)
    batch = random_batch(seed=9)
    enc = additive_encoder(scale=0.05)
    use_encoder(model, enc)
    x = {k: to_input(batch[k]) for k in FRAMES}
    whole_u, whole_r = enc(x["U0"], x["UN"]), enc(x["R0"], x["RT"])
    parts_sum = enc(x["U0"], x["Ut"]) + enc(x["Ut"], x["UN"])

    def triplet(a: torch.Tensor, p: torch.Tensor, n: torch.Tensor) -> float:
        d_pos = (a - p + 1e-6).norm(dim=1)  # torch's pairwise_distance eps
        d_neg = (a - n + 1e-6).norm(dim=1)
        return float(torch.clamp(5.0 + d_pos - d_neg, min=0).mean())
    _, parts = model.loss(batch)
    want_h = triplet(parts_sum, whole_u, whole_u.roll(1, 0))
    want_p = triplet(whole_u, whole_r, whole_r.roll(1, 0))
    assert want_h > 0 and want_p > 0  # the margin makes both non-trivial here
    assert parts["loss_h"] == pytest.approx(want_h, rel=1e-4)
    assert parts["loss_p"] == pytest.approx(want_p, rel=1e-4)


def test_loss_p_is_zero_when_u_and_r_embed_alike() -> None:
    """L_P pulls g(U0, UN) to g(R0, RT): with the same frames for U and R and far
    negatives it is 0."""
    model = make_model("case_ci_l")
    batch = random_batch(seed=4)
    batch["R0"], batch["RT"] = batch["U0"].clone(), batch["UN"].clone()
    use_encoder(model, additive_encoder(scale=1.0))
    _, parts = model.loss(batch)
    assert parts["loss_p"] == 0.0 and parts["loss_h"] == 0.0


@pytest.mark.parametrize("variant", ("case", "case_ci_l", "cpv_full"))
def test_fits_one_batch(variant: str) -> None:
    model = make_model(variant)
    batch = random_batch(b=16, seed=5)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = None
    for _ in range(100):
        loss, parts = model.loss(batch)
        first = first or parts
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert parts["loss_a"] < 0.1 * first["loss_a"]
    assert parts["accuracy"] == 1.0
    assert parts["loss"] < first["loss"]


@pytest.mark.parametrize("variant", ("case", "case_ci_l"))
def test_w_in_loss_has_the_papers_pairs_and_sign(variant: str) -> None:
    """With g(a, b) = phi(b) - phi(a), the plan loss() feeds the policy must be
    (phi(UN) - phi(Ut)) - (phi(RT) - phi(RI)): a swapped pair or sign would differ."""
    model = make_model(variant)
    batch = random_batch(seed=7)
    enc = additive_encoder(scale=1.0)
    use_encoder(model, enc)
    x = {k: to_input(batch[k]) for k in FRAMES}
    zero = torch.zeros_like(x["Ut"])
    phi = {k: enc(zero, v) for k, v in x.items()}
    seen = []
    logits = model.logits
    model.logits = lambda plan, current: seen.append(plan.detach()) or logits(plan, current)
    model.loss(batch)
    want = (phi["UN"] - phi["Ut"]) - (phi["RT"] - phi["RI"])
    torch.testing.assert_close(seen[0], want, rtol=1e-4, atol=1e-2)
    assert not torch.allclose(seen[0], -want, atol=1e-2)


# --- the training forward pass: each frame once, samples grouped by pair ----------------
def grouped_batch(pairs: int, per_pair: int, seed: int = 0) -> dict[str, torch.Tensor]:
    batch = {name: random_frames(pairs, seed * 10 + i)
             for i, name in enumerate(("U0", "UN", "R0", "RT"))}
    n = pairs * per_pair
    batch.update(Ut=random_frames(n, seed * 10 + 5), RI=random_frames(n, seed * 10 + 6))
    batch["action"] = torch.randint(0, N_ACTIONS, (n,),
                                    generator=torch.Generator().manual_seed(seed))
    batch["group"] = torch.arange(pairs).repeat_interleave(per_pair)
    return batch


@pytest.mark.parametrize("variant", VARIANTS)
def test_grouped_loss_is_the_loss_of_the_samples_listed_one_by_one(variant: str) -> None:
    """Sharing a pair's frames between its samples changes nothing but the negatives of
    the assistive losses (another pair instead of another sample): L_a and accuracy are
    those of the expanded batch; L_H and L_P are the per-pair means computed by hand."""
    model = make_model(variant, margin=1.0)
    batch = grouped_batch(pairs=4, per_pair=3, seed=2)
    group = batch["group"]
    expanded = {k: (v[group] if k in ("U0", "UN", "R0", "RT") else v)
                for k, v in batch.items() if k != "group"}
    _, grouped = model.loss(batch)
    _, one_by_one = model.loss(expanded)
    assert grouped["loss_a"] == pytest.approx(one_by_one["loss_a"], rel=1e-5)
    assert grouped["accuracy"] == one_by_one["accuracy"]
    if variant not in ASSISTIVE:
        return
    x = {k: to_input(v) for k, v in batch.items() if k in FRAMES}
    g = model.encode_pairs
    whole_u, whole_r = g(x["U0"], x["UN"]), g(x["R0"], x["RT"])
    parts = g(x["U0"][group], x["Ut"]) + g(x["Ut"], x["UN"][group])
    h = torch.nn.functional.triplet_margin_loss(parts, whole_u[group],
                                                whole_u.roll(1, 0)[group], reduction="none")
    want_h = h.view(4, 3).mean(1).mean()
    want_p = torch.nn.functional.triplet_margin_loss(whole_u, whole_r, whole_r.roll(1, 0))
    assert grouped["loss_h"] == pytest.approx(float(want_h.detach()), rel=1e-4)
    assert grouped["loss_p"] == pytest.approx(float(want_p.detach()), rel=1e-4)


def test_channels_are_part_of_the_config() -> None:
    config = ModelConfig(variant="case_ci", channels=[32, 64, 128])
    assert config.channels == (32, 64, 128)
    assert ModelConfig(**config.to_dict()) == config
    model = CaseModel(config)
    assert model.g.convs[0].out_channels == 32 and model.f.convs[4].out_channels == 128
    assert model.g.fc.in_features == 128 * 3 * 3
    for bad in ((32, 64), (32, 0, 64)):
        with pytest.raises(ValueError, match="channels"):
            ModelConfig(channels=bad)
    # A checkpoint written before the field existed loads as CPV's sizes.
    old = ModelConfig().to_dict()
    del old["channels"]
    assert ModelConfig(**old).channels == (16, 32, 64)


def test_strides_set_the_resolution_and_are_part_of_the_config() -> None:
    config = ModelConfig(variant="case_ci", channels=(8, 8, 8), strides=[2, 1])
    assert config.strides == (2, 1) and ModelConfig(**config.to_dict()) == config
    model = CaseModel(config)
    assert model.g.fc.in_features == 8 * 6 * 5 and model.f.fc.in_features == 8 * 6 * 5
    assert CaseModel(ModelConfig(channels=(8, 8, 8), strides=(1, 1))).g.fc.in_features \
        == 8 * 11 * 10
    assert CaseModel(ModelConfig(channels=(8, 8, 8))).g.fc.in_features == 8 * 3 * 3
    frames = torch.zeros(2, *OBS_SHAPE, dtype=torch.uint8)
    batch = {k: frames for k in FRAMES}
    assert model.batch_logits(batch).shape == (2, N_ACTIONS)
    for bad in ((2,), (2, 0), (1, 2, 2)):
        with pytest.raises(ValueError, match="strides"):
            ModelConfig(strides=bad)
    # A checkpoint written before the field existed loads with CPV's strides.
    old = ModelConfig().to_dict()
    del old["strides"]
    assert ModelConfig(**old).strides == (2, 2)


def test_seeded_model_depends_on_its_seed_alone() -> None:
    """seeded_model: the same seed, the same weights, whatever torch's global state; the
    global state is left as it was."""
    from case_agent.model import seeded_model

    cfg = ModelConfig(variant="case_ci", channels=(4, 4, 4), embed_dim=8, hidden=8)
    torch.manual_seed(123)
    before = torch.random.get_rng_state()
    a = seeded_model(cfg, 3).state_dict()
    assert torch.equal(torch.random.get_rng_state(), before)
    torch.rand(5)  # another global state
    b = seeded_model(cfg, 3).state_dict()
    c = seeded_model(cfg, 4).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert any(not torch.equal(a[k], c[k]) for k in a)
