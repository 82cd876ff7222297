"""Classifier benchmark: the straight / junction / turn head of a model, re-fitted on frozen q.

    python benchmarks/bench_classifier.py --data DATA --model MODEL_DIR [--also DIR ...] [--sweep] [--seeds 3]

q of every scan and map place is computed once with the model's exported descriptor (onnxruntime, 1 thread);
heads are then fitted on it with threedeg.train.classifier.fit_classifier (class-balanced batches, label
smoothing, multi-class hinge) and scored on the held-out worlds' scans (VAL_WORLDS of benchmarks/recipe.py).
Printed: the model's own classifier; the re-fit on the descriptor's training worlds alone and with the
classifier's extra worlds (recipe.CLASSIFIER_WORLDS), each over several seeds (mean ± std of macro recall,
per class, per world) with confusion matrices; each --also folder added on its own; with --sweep, a
one-factor-at-a-time sweep of the head's settings (on the shipped data: training + classifier worlds); with
--cv, leave-one-training-world-out cross-validation of such settings, which never looks at the held-out worlds
(the way ClassifierFitConfig's defaults are chosen).
Apart from --cv, held-out figures are the only ones here: choosing settings by them would overfit the held-out
set, so ClassifierFitConfig's defaults are chosen by --cv alone.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
from recipe import CLASSIFIER_SKIP, CLASSIFIER_WORLDS, TRAIN_WORLDS, VAL_WORLDS

from threedeg.model.config import CLASSES
from threedeg.model.runtime import DescriptorModel
from threedeg.train.classifier import (
    ClassifierFitConfig,
    classifier_probs,
    describe_sequences,
    fit_head,
    scores_summary,
)
from threedeg.train.data import load_sequence_images


def fit_and_score(train, val, cfg: ClassifierFitConfig, seeds) -> dict:
    runs = []
    for seed in seeds:
        t0 = time.perf_counter()
        head, _ = fit_head(train, replace(cfg, seed=seed))
        seconds = time.perf_counter() - t0
        probs = classifier_probs(head, val.q)
        r = scores_summary(probs, val.labels)
        r["per_world"] = {name: scores_summary(probs[val.sequence == i], val.labels[val.sequence == i])["macro_recall"]
                          for i, name in enumerate(val.names)}
        r["seconds"] = seconds
        r["probs"] = probs
        runs.append(r)
    first_probs = runs[0]["probs"]
    for r in runs:
        del r["probs"]
    macro = [r["macro_recall"] for r in runs]
    return {"macro_mean": float(np.mean(macro)), "macro_std": float(np.std(macro)), "runs": runs,
            "per_class_mean": {c: float(np.mean([r["recall_per_class"][c] for r in runs])) for c in CLASSES},
            "per_world_mean": {w: float(np.mean([r["per_world"][w] for r in runs])) for w in val.names},
            "confusion_sum": np.sum([r["confusion"] for r in runs], axis=0).tolist(),
            "fit_seconds_mean": float(np.mean([r["seconds"] for r in runs])), "probs_first_seed": first_probs}


def trigger_fires(probs: np.ndarray, val) -> dict:
    """Where the junction trigger (threedeg.trigger.EventTrigger, default thresholds) fires when fed each held-out
    world's scans in order, from the classifier alone (every re-localization taken as a success): fires per label."""
    from threedeg.trigger import EventTrigger

    j = CLASSES.index("junction")
    fires = {c: 0 for c in CLASSES}
    for i in range(len(val.names)):
        trig = EventTrigger()
        for p, lab in zip(probs[val.sequence == i], val.labels[val.sequence == i]):
            if trig.update(float(p[j])):
                trig.report(True)
                if lab >= 0:
                    fires[CLASSES[int(lab)]] += 1
    return fires


def show(label: str, r: dict, n_seeds: int) -> None:
    per = " ".join(f"{c} {r['per_class_mean'][c]:.3f}" for c in CLASSES)
    worlds = " ".join(f"{w} {v:.3f}" for w, v in r["per_world_mean"].items())
    print(f"{label:<44} macro {r['macro_mean']:.3f} ± {r['macro_std']:.3f} ({n_seeds} seeds; {per}; "
          f"fit {r['fit_seconds_mean']:.1f} s)")
    print(f"{'':<44} per world: {worlds}")


def show_confusion(title: str, m) -> None:
    m = np.asarray(m)
    print(f"  {title} (rows true, columns predicted)")
    print("  " + " " * 10 + "".join(f"{c:>10}" for c in CLASSES))
    for c, row in zip(CLASSES, m):
        print("  " + f"{c:<10}" + "".join(f"{x:>10d}" for x in row))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--model", type=Path, required=True, help="model folder whose descriptor gives q")
    ap.add_argument("--cache", type=Path, default=None, help="range-image cache (default DATA/.cache)")
    ap.add_argument("--also", type=Path, nargs="*", default=[], help="sequence folders to try as extra data")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--sweep", action="store_true")
    ap.add_argument("--cv", action="store_true",
                    help="leave-one-training-world-out cross-validation of the sweep's settings (no held-out data)")
    ap.add_argument("--cv-settings", type=str, default=None,
                    help='JSON list of settings for --cv instead of the built-in ones: \'[{}, {"balance": "world"}]\'')
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    model = DescriptorModel.load(a.model)
    model.set_threads(1)
    cache = a.cache or (a.data / ".cache")
    seeds = list(range(a.seeds))

    def q_of(dirs):
        return describe_sequences(model, [load_sequence_images(d, model.spec, cache) for d in dirs])

    def present(worlds):
        return [a.data / n for n, *_ in worlds if n not in CLASSIFIER_SKIP and (a.data / n / "meta.json").exists()]

    base_dirs, extra_dirs, val_dirs = present(TRAIN_WORLDS), present(CLASSIFIER_WORLDS), present(VAL_WORLDS)
    t0 = time.perf_counter()
    val = q_of(val_dirs).scans()
    base = q_of(base_dirs)
    extra = q_of(extra_dirs) if extra_dirs else None
    print(f"model {a.model}; q of {len(base.q)} + {0 if extra is None else len(extra.q)} training items and "
          f"{len(val.q)} held-out scans in {time.perf_counter() - t0:.0f} s")
    print(f"held-out worlds: {', '.join(val.names)}; class counts "
          + ", ".join(f"{c} {int(np.sum(val.labels == i))}" for i, c in enumerate(CLASSES)))

    def join(*parts):
        from threedeg.train.classifier import LabelledQ

        off = np.cumsum([0] + [len(p.names) for p in parts])
        return LabelledQ(np.concatenate([p.q for p in parts]), np.concatenate([p.labels for p in parts]),
                         np.concatenate([p.is_scan for p in parts]),
                         np.concatenate([p.sequence + o for p, o in zip(parts, off)]),
                         [n for p in parts for n in p.names])

    results: dict = {}
    if val.probs is not None:
        own = scores_summary(val.probs, val.labels)
        own["per_world"] = {n: scores_summary(val.probs[val.sequence == i], val.labels[val.sequence == i])
                            ["macro_recall"] for i, n in enumerate(val.names)}
        results["model's own classifier"] = own
        per = " ".join(f"{c} {own['recall_per_class'][c]:.3f}" for c in CLASSES)
        print(f"{'the model' + chr(39) + 's own classifier':<44} macro {own['macro_recall']:.3f} ({per})")
        print(f"{'':<44} per world: " + " ".join(f"{w} {v:.3f}" for w, v in own["per_world"].items()))
        show_confusion("the model's own classifier", own["confusion"])
    cfg = ClassifierFitConfig()
    print(f"-- re-fit, ClassifierFitConfig defaults: {cfg.to_dict()}")
    r = results["re-fit: training worlds"] = fit_and_score(base, val, cfg, seeds)
    show(f"re-fit on {len(base.names)} training worlds", r, len(seeds))
    show_confusion(f"summed over {len(seeds)} seeds", r["confusion_sum"])
    if extra is not None:
        both = join(base, extra)
        r = results["re-fit: training + classifier worlds"] = fit_and_score(both, val, cfg, seeds)
        show(f"re-fit on those + {', '.join(extra.names)}", r, len(seeds))
        show_confusion(f"summed over {len(seeds)} seeds", r["confusion_sum"])
        for d in a.also:
            r = results[f"re-fit: + {d.name}"] = fit_and_score(join(both, q_of([d])), val, cfg, seeds)
            show(f"  the same + {d.name}", r, len(seeds))
    print("-- junction trigger from the classifier alone (EventTrigger defaults; fires at scans labelled …)")
    counts = ", ".join(f"{c} {int(np.sum(val.labels == i))}" for i, c in enumerate(CLASSES))
    for name, probs in ([("the model's own classifier", val.probs)] if val.probs is not None else []) + [
            (f"re-fit ({k.split(': ')[1]}, seed 0)", results[k]["probs_first_seed"]) for k in results
            if k.startswith("re-fit: ") and not k.startswith("re-fit: + ")]:
        f = trigger_fires(probs, val)
        print(f"  {name:<54} " + ", ".join(f"{c} {f[c]}" for c in CLASSES) + f"   (held-out scans: {counts})")
    if a.sweep:
        sweep_on = both if extra is not None else base
        print(f"-- sweep (one setting changed from the defaults; on {', '.join(sweep_on.names)})")
        for over in ({"steps": 500}, {"steps": 6000}, {"hidden": 32}, {"hidden": 128}, {"hidden": 256},
                     {"dropout": 0.3}, {"weight_decay": 1e-3}, {"weight_decay": 1e-2}, {"label_smoothing": 0.0},
                     {"label_smoothing": 0.3}, {"lr": 1e-3}, {"use_map_places": False}, {"balance": "world"}):
            r = results[f"sweep {over}"] = fit_and_score(sweep_on, val, replace(cfg, **over), seeds)
            show(f"  {json.dumps(over)}", r, len(seeds))
    if a.cv:
        cv_on = both if extra is not None else base
        print(f"-- leave-one-world-out cross-validation on {', '.join(cv_on.names)} (mean macro recall over the "
              "folds whose scans hold two classes or more; seed 0); held-out worlds not used")
        settings = json.loads(a.cv_settings) if a.cv_settings else (
            {}, {"steps": 500}, {"steps": 6000}, {"hidden": 128}, {"dropout": 0.3}, {"dropout": 0.5},
            {"weight_decay": 1e-3}, {"hidden": 256, "steps": 4000, "dropout": 0.3}, {"balance": "world"})
        for over in settings:
            c, folds = replace(cfg, **over), []
            for k in range(len(cv_on.names)):
                test = cv_on.select((cv_on.sequence == k) & cv_on.is_scan & (cv_on.labels >= 0))
                if len(np.unique(test.labels)) < 2:
                    continue
                head, _ = fit_head(cv_on.select(cv_on.sequence != k), c)
                folds.append(scores_summary(classifier_probs(head, test.q), test.labels)["macro_recall"])
            results[f"cv {over}"] = {"macro_mean": float(np.mean(folds)), "folds": folds}
            print(f"  {json.dumps(over) if over else 'defaults':<52} CV macro recall {np.mean(folds):.3f} "
                  f"({len(folds)} folds)")
    if a.json:
        for r in results.values():
            r.pop("probs_first_seed", None)
        a.json.write_text(json.dumps(results, indent=2, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
