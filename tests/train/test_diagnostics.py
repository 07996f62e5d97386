import torch

from adaptlps.train.diagnostics import format_report, learning_report, loss_curves, weight_change


def test_weight_change_is_relative_and_skips_statistics():
    before = {"w": torch.ones(4), "bn.running_mean": torch.zeros(2)}
    after = {"w": torch.tensor([1.0, 1.0, 1.0, 3.0]), "bn.running_mean": torch.ones(2) * 100}
    change = weight_change(before, after)
    assert abs(change["relative"] - 1.0) < 1e-6 and change["largest"] == 2.0
    assert weight_change(before, before)["relative"] == 0.0


def _history(**terms):
    n = len(next(iter(terms.values())))
    return [{"train": {k: v[e] for k, v in terms.items()}} for e in range(n)]


def test_flat_adaptation_losses_are_reported_as_not_learned():
    w = {"w": torch.ones(3)}
    moved = {"w": torch.ones(3) * 1.5}
    flat = learning_report(
        "adaptlps", _history(ce=[2.0, 1.0], ot=[4.22, 4.31], imn=[1.0, 0.3]), w, moved
    )
    assert flat["losses"]["ce"]["flat"] is False and flat["losses"]["ot"]["flat"] is True
    assert flat["adaptation"]["flat_terms"] == ["ot"] and flat["adaptation"]["learned"] is False
    assert "DID NOT LEARN" in format_report(flat)
    ok = learning_report("adaptlps", _history(ot=[4.0, 2.0], imn=[1.0, 0.3]), w, moved)
    assert ok["adaptation"]["learned"] is True and "learned" in format_report(ok)
    rising = learning_report("adaptlps", _history(ot=[3.47, 3.79], imn=[0.32, 0.06]), w, moved)
    assert rising["losses"]["ot"]["flat"] is False  # it moved, but the wrong way
    assert rising["adaptation"]["flat_terms"] == ["ot"] and not rising["adaptation"]["learned"]


def test_a_domain_classifier_at_chance_has_not_learned():
    w = {"w": torch.ones(3)}
    chance = learning_report("udabp", _history(udabp=[0.69, 0.60], domain_acc=[0.5, 0.52]), w, w)
    assert chance["adaptation"]["domain_acc"]["above_chance"] is False
    assert chance["adaptation"]["learned"] is False
    assert "domain classifier at chance" in format_report(chance)
    above = learning_report("udabp", _history(udabp=[0.69, 0.60], domain_acc=[0.5, 0.8]), w, w)
    assert above["adaptation"]["learned"] is True
    assert loss_curves([]) == {} and "adaptation" not in learning_report("oracle", [], w, w)


def test_a_one_epoch_run_is_judged_on_its_training_curve():
    # A fine-tuning run of one epoch: its epoch mean alone cannot show a fall, its curve can.
    w, moved = {"w": torch.ones(3)}, {"w": torch.ones(3) * 1.2}
    ot = [5.0, 4.9, 4.5, 4.4, 4.0, 3.9, 3.7, 3.6, 3.5, 3.4]
    acc = [0.70, 0.68, 0.62, 0.60, 0.58, 0.55, 0.54, 0.53, 0.52, 0.51]
    curve = [
        {"step": 20 * (k + 1), "ot": o, "imn": 1.0 - 0.05 * k, "ot_mass": 1.5, "domain_acc": a}
        for k, (o, a) in enumerate(zip(ot, acc, strict=True))
    ]
    means = {"ot": sum(ot) / 10, "imn": 0.775, "ot_mass": 1.5, "domain_acc": sum(acc) / 10}
    history = [{"train": means, "train_curve": curve}]
    report = learning_report("adaptlps", history, w, moved)
    assert report["losses"]["ot"]["points"] == 10
    assert report["losses"]["ot"]["first"] == (5.0 + 4.9) / 2  # the first fifth of the points
    assert report["losses"]["ot"]["last"] == (3.5 + 3.4) / 2
    assert report["adaptation"]["learned"] is True
    assert (
        learning_report("adaptlps", [{"train": means}], w, moved)["adaptation"]["learned"] is False
    )
    udabp = learning_report("udabp", history, w, moved)["adaptation"]["domain_acc"]
    assert udabp["first"] == (0.70 + 0.68) / 2 and udabp["last"] == (0.52 + 0.51) / 2
    assert udabp["above_chance"]  # the epoch mean, 0.583, is above 0.55
