"""The diagnosis between the tested points: on a cubic I-optimal design of a truth that
stalls near alpha = 14 deg, in-sample statistics see nothing wrong and the confirmation
points show the model fails there; on a truth the model can follow, it holds its bounds.
Also: --confirm on the command line, and the improve loop."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

import tunnelsid as ts
from tunnelsid.cli import main
from tunnelsid.design import confirmation_points
from tunnelsid.model.mof import factor_levels

NOISE = 2e-4  # balance noise on CL (the fast simulated rig gives about this)


def stall_cl(alpha, de):
    """A smooth lift curve whose slope falls from 0.08 to 0.01 per deg over ~2 deg at 14."""
    soft = np.logaddexp(0.0, (alpha - 14.0) / 0.8) * 0.8
    return 0.1 + 0.08 * alpha - 0.07 * soft + 0.006 * de


def cubic_cl(alpha, de):
    return 0.1 + 0.08 * alpha - 2e-4 * alpha**2 - 4e-6 * alpha**3 + 0.006 * de + 1e-4 * alpha * de


#: An I-optimal design for a cubic in alpha and de (one exchange start: the test's budget)
SPEC = {
    "factors": {"alpha": {"range": [-4.0, 20.0]}, "de": {"range": [-10.0, 10.0]}},
    "design": {
        "kind": "i-optimal",
        "model": "cubic",
        "runs": 24,
        "center_points": 3,
        "seed": 5,
        "starts": 1,
    },
}


@pytest.fixture(scope="module")
def design():
    return ts.design(SPEC)


def campaign_table(design, truth, n_conf=16, seed=1) -> pd.DataFrame:
    """The design's points and ``n_conf`` Sobol confirmation points over the region, with
    CL = truth + N(0, NOISE), as a campaign dataset would hold them."""
    fit = design.matrix[["alpha", "de"]].copy()
    conf = pd.DataFrame(
        design.factors.decode(confirmation_points(design.factors, n_conf, 3)),
        columns=["alpha", "de"],
    )
    df = pd.concat([fit.assign(confirmation=0), conf.assign(confirmation=1)], ignore_index=True)
    df["point"] = np.arange(len(df))
    rng = np.random.default_rng(seed)
    df["CL"] = truth(df.alpha.to_numpy(), df.de.to_numpy()) + rng.normal(0, NOISE, len(df))
    return df


@pytest.fixture(scope="module")
def stalled(design):
    df = campaign_table(design, stall_cl)
    model = ts.fit(df, "CL", factors=["alpha", "de"], max_order=4)  # the demo's recipe
    return df, model, ts.diagnose(df, model)


def test_on_a_cubic_i_optimal_design_of_a_stall_the_model_fails_between_the_tested_points(
    stalled,
):
    df, model, d = stalled
    c = d.confirmation
    assert d.fails_between_points and c["fails_between_points"]
    assert c["n"] == 16 and model.n_points == 27  # fitted on the design alone
    # the in-sample validation error is well below the error between the points
    assert c["rms"] > 2 * model.info["press_rms"]
    assert c["coverage_95"] < 0.8 and c["p_value"] < 1e-6
    # where: the worst points and the first region lie past the stall, in alpha
    assert all(o["where"]["alpha"] > 14 for o in c["outside"][:2])
    lo, hi = c["regions"][0]["where"]["alpha"]
    assert lo <= 14.0 <= hi
    # what to do, naming the factor, the gap between tested levels, and a knot inside it
    assert c["advice"][0].startswith("test more levels of alpha")
    assert any("augment the design in alpha" in a for a in c["advice"])
    assert any("--knots alpha=" in a for a in c["advice"])
    assert d.statement.startswith("The model fails between the tested points")
    # the levels the advice counts are the model's (one per replicate group of the factor:
    # the design's 1.606 and 1.625 deg are one level of alpha), 11 of each factor
    fitted = df[df.confirmation == 0]
    assert c["levels"] == {f: v.size for f, v in factor_levels(fitted, ["alpha", "de"]).items()}
    assert c["levels"] == {"alpha": 11, "de": 11}
    # the fit cannot follow the stall out to alpha = 20 (residuals ~10 x the noise): the
    # points there are outliers of the fit, and the statement says they are no bad points
    assert d.outliers and all(d.frame.alpha[o["index"]] > 18 for o in d.outliers)
    assert "may be its error there, not bad points" in d.statement
    payload = d.to_json()
    assert payload["fails_between_points"] is True
    assert payload["confirmation"]["regions"][0]["where"]["alpha"] == [lo, hi]
    json.dumps(payload)  # plain JSON


def test_where_the_model_is_the_truth_it_holds_its_bounds_between_the_points(design):
    df = campaign_table(design, cubic_cl, n_conf=24, seed=2)
    terms = ["1", "alpha", "alpha^2", "alpha^3", "de", "alpha*de"]
    d = ts.diagnose(df, ts.fit(df, "CL", terms=terms))
    assert not d.fails_between_points
    # 24 points: fewer than 20 inside the 95 % intervals has probability 0.60 % (binomial)
    assert d.confirmation["n_inside_95"] >= 20
    assert "holds its bounds" in d.statement


def test_refits_of_a_diagnosis_are_judged_on_the_held_out_points(stalled):
    df, model, d = stalled
    s = d.suggestions[0]
    refit = d.add(s.id)
    assert refit.n_points == model.n_points  # still never fitted to confirmation points
    assert refit.confirmation["n"] == 16
    assert refit.confirmation["rms"] == pytest.approx(s.confirmation_rms_after, rel=1e-9)
    assert refit.history[-1]["confirmation_rms"] == pytest.approx(d.confirmation["rms"])


def test_improve_adds_effects_while_the_confirmation_error_falls(design):
    df = campaign_table(design, cubic_cl, seed=3)
    model = ts.fit(df, "CL", terms=["1", "alpha", "alpha^2", "alpha^3", "de"])  # no alpha*de
    start = ts.diagnose(df, model).confirmation["rms"]
    result = ts.improve(df, model, max_steps=3)
    assert result.validation == "confirmation"
    assert result.steps and "alpha*de" in result.steps[0]["terms"]
    rms = [start] + [s["after"] for s in result.steps]
    assert all(b < a for a, b in zip(rms, rms[1:], strict=False))
    assert result.model.confirmation["rms"] == pytest.approx(rms[-1], rel=1e-9)
    assert result.model.confirmation["rms"] < 3 * NOISE  # the noise, once the effect is in
    assert len(result.model.history) == len(result.steps) + len(model.history)
    assert result.model.info["improve"]["steps"] == result.steps
    assert result.diagnosis.model is result.model


def test_the_loop_takes_the_best_significant_effect_that_lowers_the_confirmation_error(
    stalled,
):
    """An effect significant at the tested points that raises the error between them is
    passed over; so is one that lowers it without being significant."""
    from dataclasses import replace

    from tunnelsid.diagnose.loop import next_effect

    _, _, d = stalled
    now = d.confirmation["rms"]
    base = d.suggestions[0]
    d = replace(
        d,
        suggestions=[
            replace(base, id="s1", significant=True, confirmation_rms_after=1.5 * now),
            replace(base, id="s2", significant=False, confirmation_rms_after=0.2 * now),
            replace(base, id="s3", significant=True, confirmation_rms_after=0.6 * now),
            replace(base, id="s4", significant=True, confirmation_rms_after=0.3 * now),
        ],
    )
    pick, after = next_effect(d)
    assert pick.id == "s3" and after == pytest.approx(0.6 * now)
    d = replace(d, suggestions=d.suggestions[:2])
    assert next_effect(d) == (None, now)


def test_fit_and_diagnose_take_a_users_confirmation_table(stalled, tmp_path, capsys):
    df = stalled[0]
    fit_rows = df[df.confirmation == 0].drop(columns="confirmation")
    conf = df[df.confirmation == 1].drop(columns="confirmation")
    data, conf_path, model_path = tmp_path / "p.csv", tmp_path / "c.csv", tmp_path / "m.json"
    fit_rows.to_csv(data, index=False)
    conf.to_csv(conf_path, index=False)
    args = ["fit", str(data), "-r", "CL", "--factors", "alpha,de", "--max-order", "4"]
    assert main([*args, "--confirm", str(conf_path), "-o", str(model_path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["n_points"] == 27 and out["confirmation"]["n"] == 16
    assert out["confirmation"]["source"] == "table"
    assert out["confirmation"]["fails_between_points"] is True
    argv = ["diagnose", str(data), "-m", str(model_path), "--confirm", str(conf_path), "--json"]
    assert main(argv) == 0
    diag = json.loads(capsys.readouterr().out)
    assert diag["fails_between_points"] is True and diag["n_points"] == 27
    assert main([*args, "--confirm", str(conf_path), "--improve", "--json"]) == 0
    improved = json.loads(capsys.readouterr().out)
    assert improved["info"]["improve"]["validation"] == "confirmation"
    assert improved["info"]["improve"]["steps"] == []  # as in the Python API on the stall
    assert improved["confirmation"]["rms"] == pytest.approx(out["confirmation"]["rms"])
    assert main([*args, "--confirm", str(tmp_path / "missing.csv")]) == 2
