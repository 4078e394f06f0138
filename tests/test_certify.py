"""Unbounded GRU certificates: sound enclosures, certificates for compiled DFAs, none for
faulty models, an independent checker that rejects tampering, and the CLI."""

import dataclasses
import json

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from teamdfa.automata.dfa import DFA
from teamdfa.extract.checkpoint import save_model
from teamdfa.extract.compile import compile_dfa, compile_dfas
from teamdfa.extract.model import round_to_grid
from teamdfa.verify import _bounds
from teamdfa.verify.certify import (
    Certificate,
    CertificateError,
    CertifyConfig,
    certify_task,
    check_certificate,
    load_certificate,
    weights_sha256,
)
from teamdfa.verify.cli import main
from teamdfa.verify.faults import FaultError, mutate_transition, perturb_weights

from tests.strategies import dfas

torch.set_num_threads(1)
U64 = 2.0**-53
FAST = CertifyConfig(sample_words=40, sample_length=12, radius=False, time_limit_s=20)
SPEC = DFA.from_dict(
    {"find": {"Blue": "carry"}, "carry": {"Switch": "goal", "Lost": "find"}, "goal": {}},
    events=["Blue", "Switch", "Lost", "No event"],
    initial="find",
)


def _cell_and_gru(seed: int, hidden: int, n_events: int, scale: float):
    """A random torch GRU (float64) and its CellWeights (2-d command)."""
    torch.manual_seed(seed)
    gru = torch.nn.GRU(n_events + 2, hidden, batch_first=True).double()
    with torch.no_grad():
        for p in gru.parameters():
            p.mul_(scale)
    rng = np.random.default_rng(seed)

    def arr(t):
        return t.detach().numpy().copy()

    cell = _bounds.CellWeights(
        w_ih=arr(gru.weight_ih_l0),
        w_hh=arr(gru.weight_hh_l0),
        b_ih=arr(gru.bias_ih_l0),
        b_hh=arr(gru.bias_hh_l0),
        n_events=n_events,
        x_init=np.zeros(hidden),
        dec_w=rng.normal(size=(3, hidden)),
        dec_b=rng.normal(size=3),
        no_event=n_events - 1,
    )
    return cell, gru


# ------------------------------------------------------------------ enclosures
@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    hidden=st.integers(1, 12),
    scale=st.sampled_from([0.5, 2.0, 6.0]),
    width=st.sampled_from([0.0, 1e-6, 1e-2, 0.3]),
    command_radius=st.sampled_from([0.0, 0.05]),
    levels=st.sampled_from([0, 1, 4]),
)
def test_step_enclosures_contain_every_torch_step(seed, hidden, scale, width, command_radius,
                                                  levels):  # fmt: skip
    cell, gru = _cell_and_gru(seed, hidden, 3, scale)
    cell = dataclasses.replace(cell, levels=levels)
    rng = np.random.default_rng(seed + 1)
    lo = rng.uniform(-1, 1, size=(2, hidden))
    hi = lo + width * rng.uniform(0, 1, size=(2, hidden))
    letters = np.array([[1.0, 0, 0], [0, 1, 0], [1, 1, 0], [0, 0, 0]])
    command = rng.normal(size=2)
    command_r = np.full(2, command_radius)
    gc, gr = cell.input_gate_bounds(letters, command, command_r, U64)
    gens = cell.command_generators(command_r)
    boxes = [
        _bounds.interval_step(cell, lo, hi, gc, gr, U64),
        _bounds.zonotope_step(cell, lo, hi, gc, gr, U64, gens),
    ]
    n = 300
    for b in range(2):
        h = rng.uniform(lo[b], hi[b], size=(n, hidden))
        corners = rng.integers(0, 2, size=(50, hidden)).astype(bool)
        h[:50] = np.where(corners, hi[b], lo[b])
        c = command + rng.uniform(-1, 1, size=(n, 2)) * command_r
        for a, letter in enumerate(letters):
            x = np.concatenate([np.tile(letter, (n, 1)), c], 1)
            with torch.no_grad():
                out = gru(torch.tensor(x)[:, None], torch.tensor(h)[None])[0][:, 0]
                out = round_to_grid(out, levels).numpy()
            for box_lo, box_hi in boxes:
                assert (out >= box_lo[b, a]).all() and (out <= box_hi[b, a]).all()


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), norm=st.sampled_from(["l2", "linf"]),
       radius=st.sampled_from([0.0, 0.01, 0.5]))  # fmt: skip
def test_mlp_bounds_contain_the_ball(seed, norm, radius):
    rng = np.random.default_rng(seed)
    layers = [
        (rng.normal(size=(6, 5)), rng.normal(size=6)),
        (rng.normal(size=(3, 6)), rng.normal(size=3)),
    ]
    x0 = rng.normal(size=5)
    center, rad = _bounds.mlp_bounds(layers, x0, radius, norm, U64)
    directions = rng.normal(size=(400, 5))
    if norm == "l2":
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    else:
        directions = np.sign(directions)
    points = x0 + radius * rng.uniform(0, 1, size=(400, 1)) ** 0.2 * directions
    out = np.maximum(points @ layers[0][0].T + layers[0][1], 0) @ layers[1][0].T + layers[1][1]
    assert (np.abs(out - center) <= rad).all()


def test_decoder_margin_is_a_lower_bound():
    rng = np.random.default_rng(3)
    cell, _ = _cell_and_gru(3, 5, 3, 1.0)
    lo = rng.uniform(-1, 1, size=(4, 5))
    hi = lo + 0.1
    classes = np.array([0, 1, 2, 0])
    margins = _bounds.decoder_margins(cell, lo, hi, classes, U64)
    for b in range(4):
        h = rng.uniform(lo[b], hi[b], size=(2000, 5))
        logits = h @ cell.dec_w.T + cell.dec_b
        own = logits[:, classes[b]]
        others = np.delete(logits, classes[b], axis=1).max(1)
        assert (own - others >= margins[b]).all()


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), hidden=st.integers(1, 10),
       scale=st.sampled_from([0.5, 2.0, 6.0]))  # fmt: skip
def test_step_jacobian_matches_torch_autograd(seed, hidden, scale):
    cell, gru = _cell_and_gru(seed, hidden, 3, scale)
    rng = np.random.default_rng(seed + 2)
    h = rng.uniform(-1, 1, size=(4, hidden))
    x = np.concatenate([np.eye(3)[rng.integers(0, 3, 4)], rng.normal(size=(4, 2))], 1)
    gates = x @ cell.w_ih.T + cell.b_ih
    jac = cell.jacobian(h, gates)
    for b in range(4):
        def step(state, b=b):
            return gru(torch.tensor(x[b])[None, None], state[None, None])[1][0, 0]

        expected = torch.autograd.functional.jacobian(step, torch.tensor(h[b])).numpy()
        np.testing.assert_allclose(jac[b], expected, atol=1e-10)


def test_expansion_separates_a_compiled_gru_from_the_shipped_distiller():
    from teamdfa.automata.library import load_library
    from teamdfa.extract.distill import load_pretrained, pretrained_commands

    task = load_library()["T0"]
    compiled = certify_task(compile_dfa(task.dfa), task.dfa, None, FAST)
    assert compiled.certified and compiled.expansion["at_least_one"] == 0.0
    assert compiled.expansion["median_rho"] < 0.5 and compiled.expansion["pairs"] > 0
    assert compiled.expansion["worst_letter_box_growth"] < 1.0
    command = pretrained_commands()["T0"]
    trained = certify_task(load_pretrained(), task, command.embedding, FAST,
                           tokens=command.tokens, token_mask=command.token_mask)  # fmt: skip
    assert not trained.certified
    assert trained.expansion["at_least_one"] > 0.5 and trained.expansion["median_rho"] >= 1
    assert "the step expands" in trained.summary()
    assert trained.expansion["worst_letter_box_growth"] > 1.0  # boxes widen: Status, README
    assert trained.expansion["worst_letter"] in load_pretrained().config.events
    assert "widens a small box" in trained.summary()
    assert trained.to_dict()["expansion"] == trained.expansion


# ---------------------------------------------------------- compiled DFAs
@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(dfas(max_states=4, events=("a", "b", "c"), labels=True))
def test_compiled_dfas_are_certified(dfa):
    model = compile_dfa(dfa)
    result = certify_task(model, dfa, None, FAST)
    assert result.certified, result.failure
    check = check_certificate(result.certificate, model, spec=dfa)
    assert check.valid, check.problems
    assert check.min_decoder_margin > 0 and check.min_containment_margin >= 0
    again = Certificate.from_dict(json.loads(result.certificate.to_json()))
    assert check_certificate(again, model, spec=dfa).valid


@settings(max_examples=16, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(dfas(max_states=4, events=("a", "b", "c"), labels=True, min_states=2), st.integers(0, 99),
       st.sampled_from([0, 2]))  # fmt: skip
def test_a_compiled_mutant_is_never_certified(dfa, seed, levels):
    """Continuous or quantized (levels 2: the exact grid search)."""
    try:
        mutation = mutate_transition(dfa, seed)
    except FaultError:
        return  # no observable single-transition fault in this DFA
    faulty = compile_dfa(mutation.dfa, events=(*dfa.events, "No event"))
    if levels:
        faulty = _quantized(faulty, levels)
    result = certify_task(faulty, dfa, None, FAST)
    assert not result.certified
    if not levels:
        # Continuous: a sampled word meets the fault, or no word does and the search's
        # enclosure of an image mixes sub-tasks first (hypothesis found one: 4 states, the
        # fault 0 -c-> 1 between two "find" states, witness a b c c c): refused either way.
        assert result.failure.reason in ("mismatch", "decoder margin")
        return
    assert result.failure.reason == "mismatch"
    # With (almost) no sampled words, the search itself meets the wrong grid point, and
    # its word is a real counterexample: replayed on torch, the last sub-task is wrong.
    # With max_counterexamples it goes on and collects more, each one real.
    blind = dataclasses.replace(FAST, sample_words=1, sample_length=1, max_counterexamples=5)
    result = certify_task(faulty, dfa, None, blind)
    assert result.failure.reason == "mismatch" and result.failure.word is not None
    assert 1 <= len(result.counterexamples) <= 6 and result.failure.word in result.counterexamples
    events = faulty.config.events
    for word in result.counterexamples:
        codes = [events.index("No event")] + [events.index(e) for e in word]
        with torch.no_grad():
            logits, _ = faulty(faulty.one_hot(torch.tensor([codes])),
                               torch.zeros(1, faulty.config.embed_dim, dtype=torch.float64))  # fmt: skip
        got = [faulty.config.subtasks[c] for c in logits.argmax(-1)[0].tolist()]
        spec_word = [e for e in word if e != "No event"]  # "No event" keeps the spec state
        assert got[-1] != str(dfa.run_labels(spec_word)[-1])




def _quantized(model, levels: int = 1):
    """The model with its state rounded to the grid k / levels after every step."""
    model.config = dataclasses.replace(model.config, state_levels=levels)
    return model


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(dfas(max_states=4, events=("a", "b", "c"), labels=True))
def test_quantized_compiled_dfas_are_certified_by_grid_points(dfa):
    """A compiled GRU sits within 1e-20 of the corners: rounded to {-1, 0, 1} it is the
    same machine, and every region of its certificate is a grid point (plus the seed
    margin), since no enclosure straddles a rounding threshold."""
    model = _quantized(compile_dfa(dfa))
    result = certify_task(model, dfa, None, FAST)
    assert result.certified, result.failure
    cert = result.certificate
    assert cert.state_levels == 1
    widths = cert.regions.hi - cert.regions.lo
    assert widths.max() <= 2 * FAST.seed_margin + 1e-9
    centers = (cert.regions.hi + cert.regions.lo) / 2
    np.testing.assert_allclose(centers, np.round(centers), atol=1e-9)
    check = check_certificate(Certificate.from_dict(json.loads(cert.to_json())), model, spec=dfa)
    assert check.valid, check.problems
    continuous = compile_dfa(dfa)  # the same weights, no rounding: another model
    assert weights_sha256(continuous) == cert.weights_sha256
    again = check_certificate(cert, continuous, spec=dfa)
    assert not again.valid and any("state_levels" in p for p in again.problems)


@pytest.mark.parametrize("levels", [0, 1])
@pytest.mark.parametrize("seed", range(4))
def test_perturbed_weights_certified_only_if_right(seed, levels):
    """Soundness against unknown faults (for a quantized state with the rounding in the
    loop): whenever a perturbed model is certified, long random words replayed on torch's
    GRU follow the spec."""
    scale = 1.0 + seed if levels else 0.5 + 0.5 * seed
    model = perturb_weights(compile_dfa(SPEC), scale=scale, seed=seed, parameters=("gru.",))
    if levels:
        model = _quantized(model, levels)
    result = certify_task(model, SPEC, None, FAST)
    if not result.certified:
        failure = result.failure
        # The failure names a state and letter, or the initial state (an empty word).
        assert failure.state is not None or failure.word == ()
        return
    rng = np.random.default_rng(seed)
    events = model.config.events
    words = rng.integers(0, len(events), size=(64, 200))
    inputs = torch.nn.functional.one_hot(torch.tensor(words), len(events)).double()
    inputs = torch.cat([model.one_hot(torch.full((64, 1), events.index("No event"))), inputs], 1)
    with torch.no_grad():
        logits, hidden = model(inputs, torch.zeros(64, model.config.embed_dim, dtype=torch.float64))
    if levels:
        assert torch.equal(hidden * levels, torch.round(hidden * levels))
    got = logits.argmax(-1).numpy()
    for row in range(64):
        expected = SPEC.run_labels([events[k] for k in words[row]])
        assert [model.config.subtasks[c] for c in got[row]] == [str(x) for x in expected]


def test_float32_precision():
    model = compile_dfa(SPEC)
    cfg = CertifyConfig(sample_words=40, sample_length=12, radius=False, precision="float32")
    result = certify_task(model, SPEC, None, cfg)
    assert result.certified and result.certificate.precision == "float32"
    assert check_certificate(result.certificate, model.float(), spec=SPEC).valid


def test_the_neutral_drop_letter_of_compiled_models_is_not_closed():
    """On an all-zero input the compiled GRU keeps its state exactly (update gate 1): a
    neutral direction, which outward rounding cannot close; reported at that letter."""
    cfg = CertifyConfig(sample_words=40, sample_length=12, radius=False, include_drop=True,
                        max_sweeps=30)  # fmt: skip
    result = certify_task(compile_dfa(SPEC), SPEC, None, cfg)
    assert not result.certified
    assert result.failure.reason == "no fixed point" and result.failure.event == "(none)"


def test_simultaneous_letters():
    model = compile_dfa(SPEC)
    cfg = CertifyConfig(sample_words=40, sample_length=12, radius=False, simultaneous="sequential")
    result = certify_task(model, SPEC, None, cfg)
    # Multi-hot inputs are outside the compiled construction: it must not be certified
    # unless the GRU really follows the sequential semantics on them.
    if result.certified:
        assert check_certificate(result.certificate, model, spec=SPEC).valid
    else:
        assert "+" in (result.failure.event or "") or result.failure.word


# ------------------------------------------------------------ language side
def test_certified_radius_stays_below_the_other_command():
    other = SPEC.replace(table=[[0, 0, 0, 0], [1, 1, 1, 1], [2, 2, 2, 2]])
    rng = np.random.default_rng(0)
    embeddings = rng.normal(size=(2, 16))
    model = compile_dfas([SPEC, other], embeddings, embed_dim=16)
    cfg = CertifyConfig(sample_words=40, sample_length=12, max_radius=8.0, radius_steps=10)
    result = certify_task(model, SPEC, embeddings[0], cfg)
    assert result.certified and result.radius > 0
    # Every command within the radius maps to SPEC; the other command does not.
    assert result.radius < np.linalg.norm(embeddings[0] - embeddings[1])
    check = check_certificate(result.certificate, model, spec=SPEC)
    assert check.valid and check.radius == result.radius
    assert not certify_task(model, SPEC, embeddings[1], cfg).certified


# -------------------------------------------------------------- the checker
@pytest.fixture(scope="module")
def certified():
    model = compile_dfa(SPEC)
    result = certify_task(model, SPEC, None, CertifyConfig(sample_words=40, sample_length=12,
                                                          max_radius=0.5, radius_steps=2))  # fmt: skip
    assert result.certified
    return model, result.certificate


def _tampered(certificate, change):
    data = json.loads(certificate.to_json())
    change(data)
    return Certificate.from_dict(data)


def test_checker_rejects_a_shrunk_region(certified):
    model, cert = certified

    def shrink(data):
        region = data["regions"]
        k = region["transitions"][0][0]
        region["lo"][k] = [
            v + 0.5 * (h - v) + 1e-3 for v, h in zip(region["lo"][k], region["hi"][k], strict=True)
        ]

    result = check_certificate(_tampered(cert, shrink), model)
    assert not result.valid and any("not inside" in p or "initial" in p for p in result.problems)


def test_checker_rejects_a_wrong_table_and_a_wrong_spec(certified):
    model, cert = certified

    def retarget(data):
        table = data["spec"]["table"]
        table[0][0] = (table[0][0] + 1) % len(table)

    assert not check_certificate(_tampered(cert, retarget), model).valid
    mutant = mutate_transition(SPEC, 1).dfa
    result = check_certificate(cert, model, spec=mutant)
    assert not result.valid and any("table differs" in p for p in result.problems)


def test_checker_rejects_other_weights(certified):
    model, cert = certified
    other = perturb_weights(model, 0.3, seed=0, parameters=("gru.",))
    result = check_certificate(cert, other)
    assert not result.valid and "sha256" in result.problems[0]
    forged = _tampered(cert, lambda d: d.update(weights_sha256=weights_sha256(other)))
    assert forged.weights_sha256 == weights_sha256(other)
    assert all("sha256" not in p for p in check_certificate(forged, other).problems)


def test_certificate_file_errors(tmp_path):
    with pytest.raises(CertificateError, match="no certificate file"):
        load_certificate(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text('{"format": "other"}')
    with pytest.raises(CertificateError, match="not a certificate"):
        load_certificate(tmp_path / "bad.json")


# ------------------------------------------------------------------- the CLI
def test_check_certificate_cli(certified, tmp_path, capsys, monkeypatch):
    from teamdfa.verify import cli

    if "teamdfa.verify.cli_certify" not in cli.COMMAND_MODULES:  # until the lead registers it
        monkeypatch.setattr(
            cli, "COMMAND_MODULES", (*cli.COMMAND_MODULES, "teamdfa.verify.cli_certify")
        )
    model, cert = certified
    folder = save_model(model, tmp_path / "model")
    path = cert.save(tmp_path / "cert.json")
    assert main(["check-certificate", str(path), str(folder)]) == 0
    assert "VALID" in capsys.readouterr().out
    bad = _tampered(cert, lambda d: d["regions"]["hi"][0].__setitem__(0, -5.0))
    bad_path = bad.save(tmp_path / "bad.json")
    assert main(["check-certificate", str(bad_path), str(folder), "--json"]) == 1
    assert json.loads(capsys.readouterr().out)["valid"] is False
    assert main(["check-certificate", str(tmp_path / "nope.json"), str(folder)]) == 2


def test_certify_for_cli(tmp_path):
    import argparse

    from teamdfa.verify.cli_certify import add_certify_arguments, certify_for_cli

    parser = argparse.ArgumentParser()
    add_certify_arguments(parser)
    args = parser.parse_args(["--certify", "--certify-max-radius", "0.25",
                              "--certificates", str(tmp_path / "certs")])  # fmt: skip
    wrong = mutate_transition(SPEC, 0).dfa
    model = compile_dfa(SPEC)
    report = certify_for_cli(args, model, [SPEC, wrong], embedder=None)
    assert [r.certified for r in report.results] == [True, False]
    text = report.to_markdown()
    assert "not certified" in text and "1/2 certified" in text
    assert len(report.written) == 1
    assert check_certificate(next(iter(report.written.values())), model, spec=SPEC).valid


@pytest.mark.parametrize("encoder", ["tokens", "attention"])
def test_token_features_are_the_models_own_encoder(encoder):
    """The command features the certificate bounds are what the model computes, padding
    included (a private copy of the encoder once drifted from it)."""
    import torch
    from teamdfa.extract.model import Distiller, DistillerConfig
    from teamdfa.verify.certify import _mlp_features

    torch.manual_seed(0)
    config = DistillerConfig(events=("a", "No event"), subtasks=("s0", "s1"), embed_dim=6,
                             hidden=8, command_hidden=(8,), command_dim=4,
                             command_encoder=encoder, token_dim=4)  # fmt: skip
    model = Distiller(config).to(torch.float64)
    rng = np.random.default_rng(0)
    embedding, tokens = rng.normal(size=6), rng.normal(size=(7, 6))
    mask = np.arange(7) < 4  # three padding tokens after four real ones
    features, slack = _mlp_features(model, embedding, tokens, mask)
    with torch.no_grad():
        pooled = model.pool_tokens(torch.as_tensor(tokens)[None], torch.as_tensor(mask)[None])
    want = np.concatenate([embedding, pooled[0].numpy()])
    np.testing.assert_allclose(features, want, rtol=0, atol=1e-12)
    assert (slack >= 0).all()
