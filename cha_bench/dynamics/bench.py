"""`cha bench dynamics`: the cloth dynamics network against its baselines, measured in one run.

Held-out data: subjects (body shapes) and motion clips that the checkpoint's training recipe did
not use (its `held_out` entry: clips and the first held-out subject seed; for older
checkpoints, the complement of the recipe's clips and seeds). The T-shirt and pants are worn
together by one subject (the T-shirt over the pants); the dress and the tank top each by
another; every garment is resampled to `vertex_budget` vertices so the reference solver stays
affordable, starts at its skinned first frame pushed clear of the body (4 mm), at rest.

Tables (ε_g: Chamfer distance to the reference solver's rollout, mean over frames, mm; ε_e:
mean frame energy, J (cha_core.metrics.frame_energy); ε_c: GAPS collision rate, % of garment
vertices inside the body, mean over frames; ms/frame: wall time of the method on this machine):
- Table I: skinning only, SNUG-like pose MLP, HOOD-like topology graph, ours trained with the
  same short budget, ours (the checkpoint) without / with global optimisation, newton Style3D
  1×5 and the reference solver (cha_core.physics.ClothSolver) itself.
- Table VI: global optimisation without E_spat / E_temp / E_sep / all, on the T-shirt + pants
  (layer crossings: % of T-shirt vertices over the pants that are inside the pants).
- Generalisation: the checkpoint on unseen garment sizes and body shapes (T-shirt).
- Speed: T-shirt + pants together at 2k–16k garment vertices: ours vs newton Style3D 1×5.
- Accuracy vs time: inference knobs of the checkpoint (K, coarse ratio, graph rebuild interval,
  global-optimisation iterations, tether slack) and small variants trained with the short budget
  (message-passing steps, latent size); table and Pareto PNG.
Reference rollouts and the short trainings are cached under OUT/cache, keyed by their inputs
(cha_bench.common.ResultCache). The sequences are built in cases.py, the methods run in
rollouts.py and are scored and printed in tables.py.

    cha bench dynamics [--quick] [--checkpoint PATH] [--out out/bench] [--no-newton] [--no-cache]
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from cha_bench.common import ResultCache
from cha_bench.dynamics.baselines import PoseMLPBaseline, PoseMLPConfig, skinned_motion, train_graph_model
from cha_bench.dynamics.cases import OutfitCase, custom_avatar, held_out_split, outfit_case
from cha_bench.dynamics.rollouts import (Rollout, load_dynamics, make_optimizer, newton_rollout, reference_rollout,
                                         rollout_network, skinning_rollout)
from cha_bench.dynamics.tables import (Row, format_rows, format_speed, format_sweep, layer_crossing, mean_rows,
                                       plot_pareto, plot_table, score_rollout)
from cha_bench.dynamics.timing import SPEED_VERTEX_COUNTS
from cha_bench.physics.sweep import describe
from cha_core.dynamics.features import FeatureConfig
from cha_core.dynamics.global_opt import GlobalOptConfig
from cha_core.dynamics.inference import DEFAULT_CHECKPOINT, ClothDynamics, Projection
from cha_core.dynamics.model import LevelConfig, ModelConfig
from cha_core.dynamics.train import TrainConfig
from cha_core.garments import GarmentSize
from cha_core.physics import SolverConfig


@dataclass(frozen=True)
class BenchConfig:
    """Sizes of the run (defaults: the full run; QUICK: the smoke test).

    frames: clip frames per held-out sequence; vertex_budget: Table I garment resolution;
    reference: the reference solver's settings; generalisation_*: the size / shape study;
    speed_budgets: total garment vertices (T-shirt + pants) of the speed test, speed_frames timed
    frames each; snug: the SNUG-like budget per garment, trained on snug_frames frames of each
    training clip; graph_steps / graph_minutes: the short training budget of the HOOD-like model,
    of ours-short and of each trained sweep variant, on training_sequences sequences of
    training_frames frames from the checkpoint's recipe; sweep_*: the accuracy-vs-time knobs.
    """

    garments: tuple[str, ...] = ("tshirt", "pants", "dress", "tanktop")
    frames: int = 10
    vertex_budget: int = 1000
    reference: SolverConfig = SolverConfig(tolerance=1.0, max_iterations=20)
    generalisation_budget: int = 600
    generalisation_frames: int = 8
    sizes: tuple[tuple[str, GarmentSize], ...] = (
        ("tight", GarmentSize(ease_m=0.004)), ("loose", GarmentSize(ease_m=0.05)),
        ("long", GarmentSize(length=1.4, sleeve_length=1.4)))
    shapes: tuple[tuple[str, tuple[tuple[str, float], ...]], ...] = (
        ("heavy", (("weight", 1.0), ("muscle", 0.2))), ("slim tall", (("weight", 0.0), ("height", 1.0))))
    speed_budgets: tuple[int, ...] = SPEED_VERTEX_COUNTS
    speed_frames: int = 12
    snug: PoseMLPConfig = PoseMLPConfig(steps=400, minutes=0.75)
    snug_frames: int = 40
    graph_steps: int = 600
    graph_minutes: float = 2.0
    training_sequences: int = 6
    training_frames: int = 40
    sweep_k: tuple[int, ...] = (4, 6, 8, 12)
    sweep_coarse_ratio: tuple[float, ...] = (0.05, 0.1, 0.2)
    sweep_rebuild: tuple[int, ...] = (1, 10)
    sweep_global_iterations: tuple[int, ...] = (1, 3, 10)
    sweep_tether_slack: tuple[float, ...] = (0.0, 0.015, 0.03, 0.06)
    sweep_variants: tuple[tuple[str, ModelConfig], ...] = (
        ("mp steps 2/1", ModelConfig(LevelConfig(48, 2), LevelConfig(24, 1))),
        ("latent 16/8", ModelConfig(LevelConfig(16, 4), LevelConfig(8, 1))))
    variant_minutes: float = 1.0
    global_opt: GlobalOptConfig = field(default_factory=GlobalOptConfig)

    def validate(self) -> None:
        if not self.garments or self.frames < 2 or self.generalisation_frames < 2 or self.speed_frames < 2:
            raise ValueError(f"need garments and >= 2 frames everywhere: {self}")
        if min(self.vertex_budget, self.generalisation_budget, *self.speed_budgets) < 50:
            raise ValueError("vertex budgets must be >= 50")
        if self.training_sequences < 1 or self.training_frames < 3 or self.snug_frames < 3:
            raise ValueError("need >= 1 training sequence of >= 3 frames")


QUICK = BenchConfig(
    garments=("tshirt", "pants"), frames=3, vertex_budget=250, generalisation_budget=200, generalisation_frames=3,
    sizes=(("loose", GarmentSize(ease_m=0.05)),), shapes=(("heavy", (("weight", 1.0),)),),
    speed_budgets=(500, 1000), speed_frames=3, snug=PoseMLPConfig(hidden=32, steps=15, minutes=0.2, batch=2),
    snug_frames=8, graph_steps=6, graph_minutes=0.2, training_sequences=1, training_frames=6,
    sweep_k=(4, 8), sweep_coarse_ratio=(0.2,), sweep_rebuild=(1,), sweep_global_iterations=(1,),
    sweep_tether_slack=(0.0,), sweep_variants=(("latent 8/4", ModelConfig(LevelConfig(8, 1), LevelConfig(4, 1))),), variant_minutes=0.1)


class DynamicsBench:
    """Builds the held-out cases, trains the baselines and fills the tables (see module docstring)."""

    def __init__(self, checkpoint: dict, config: BenchConfig, cache: ResultCache, newton: bool, progress: bool = True,
                 log=print, garment_threads: int = 1):
        from cha_core.body.anny_backend import AnnyBody
        from cha_core.motion.library import list_clips

        config.validate()
        self.checkpoint, self.config, self.cache, self.newton, self.progress, self.log = (
            checkpoint, config, cache, newton, progress, log)
        self.held_out = held_out_split(checkpoint, list_clips())
        self.anny = AnnyBody()
        self.ours = load_dynamics(checkpoint, garment_threads)
        self.outfits = self._table_outfits()
        self._references: dict[str, np.ndarray] = {}
        self._reference_ms: dict[str, float] = {}
        self.reference_computed_s = self.reference_cached_s = 0.0  # solver seconds run now / saved by the cache

    def _table_outfits(self) -> list[OutfitCase]:
        from cha_core.data import make_subject

        config, held = self.config, self.held_out
        groups: list[tuple[str, ...]] = []
        if "pants" in config.garments and "tshirt" in config.garments:
            groups.append(("pants", "tshirt"))
        groups += [(name,) for name in config.garments if not (groups and name in groups[0])]
        outfits = []
        for index, group in enumerate(tqdm(groups, desc="held-out subjects", disable=not self.progress)):
            seed, clip = held.seeds[index], held.clips[index % len(held.clips)]
            subject = make_subject(seed, f"bench-{seed}", outfit=group, anny=self.anny)
            outfits.append(outfit_case(f"subject {seed}", subject.avatar, clip, config.frames, config.vertex_budget))
        return outfits

    def reference(self, outfit: OutfitCase, garment_type: str) -> np.ndarray:
        """The reference rollout (T, V, 3) of a garment; its ms/frame (measured when it was computed)
        goes to _reference_ms."""
        case = outfit.garment(garment_type)
        scene = case.scene
        if scene.name not in self._references:
            inputs = (scene.rest_vertices, scene.faces, scene.initial_positions, case.previous, scene.body_vertices,
                      asdict(scene.material), repr(self.config.reference), scene.dt)
            stored = self.cache.lookup("reference", inputs, store="npz")
            if stored is None:
                positions, ms = reference_rollout(case, self.config.reference, self.progress)
                self.cache.store("reference", inputs, {"positions": positions, "ms": ms}, store="npz")
                self.reference_computed_s += 1e-3 * (scene.frame_count - 1) * ms
            else:
                positions, ms = stored["positions"], float(stored["ms"])
                self.reference_cached_s += 1e-3 * (scene.frame_count - 1) * ms
            self._references[scene.name], self._reference_ms[scene.name] = positions, ms
        return self._references[scene.name]

    # --- trained baselines (short budget, cached)

    def training_sequences(self):
        from cha_core.dynamics.sequences import build_sequences, recipe_from_dicts

        if not hasattr(self, "_sequences"):
            recipe = recipe_from_dicts(self.checkpoint.get("recipe") or [])[: self.config.training_sequences]
            if not recipe:
                raise ValueError("the checkpoint has no training recipe to train the baselines on")
            recipe = [replace(item, frames=min(item.frames, self.config.training_frames)) for item in recipe]
            self._recipe = recipe
            self._sequences = build_sequences(recipe, progress=self.progress)
        return self._sequences

    def short_trained(self, label: str, model_config: ModelConfig, topology: bool, minutes: float) -> dict:
        feature_config = FeatureConfig(**self.checkpoint["feature_config"])
        config = self.config

        def train() -> dict:
            self.log(f"training {label}: <= {config.graph_steps} steps / {minutes:g} min")
            return train_graph_model(self.training_sequences(), model_config, feature_config, config.graph_steps,
                                     minutes, topology, progress=self.progress)

        key = (label, asdict(model_config), asdict(feature_config), asdict(TrainConfig()), topology, config.graph_steps,
               minutes, config.training_frames, (self.checkpoint.get("recipe") or [])[: config.training_sequences])
        return self.cache.get("graph", key, train)

    def snug(self, outfit: OutfitCase, garment_type: str) -> PoseMLPBaseline:
        from cha_core.motion.library import load_clip
        from cha_core.data.subjects import tpose_joints

        case, config = outfit.garment(garment_type), self.config
        scene = case.scene
        baseline = PoseMLPBaseline(scene.rest_vertices, scene.faces, scene.material, config.snug)
        key = (scene.rest_vertices, scene.faces, asdict(scene.material), asdict(config.snug), config.snug_frames,
               self.held_out.training_clips)

        def train() -> dict:
            motions = []
            for clip_name in self.held_out.training_clips:
                clip = load_clip(clip_name, target_rest_joints=tpose_joints(outfit.avatar))
                params = [clip.params(frame) for frame in range(min(clip.frame_count, config.snug_frames))]
                motions.append(skinned_motion(outfit.avatar, case.index, params, 1.0 / float(clip.fps)))
            history = baseline.train(motions, progress=self.progress)
            return {"model": baseline.model.state_dict(), "history": history, "seconds": baseline.seconds}

        state = self.cache.get("snug", key, train)
        baseline.model.load_state_dict(state["model"])
        baseline.history, baseline.seconds = state["history"], state["seconds"]
        return baseline

    # --- tables

    def table_one(self) -> tuple[list[Row], dict]:
        config = self.config
        hood_config = self.ours.model.config
        hood = ClothDynamics(self.short_trained("HOOD-like", hood_config, True, config.graph_minutes))
        ours_short = ClothDynamics(self.short_trained("ours-short", hood_config, False, config.graph_minutes))
        rows: list[Row] = []
        snug_notes = {}
        cases = [(outfit, case.garment_type) for outfit in self.outfits for case in outfit.garments]
        for outfit, garment_type in tqdm(cases, desc="Table I", disable=not self.progress):
            case = outfit.garment(garment_type)
            reference = self.reference(outfit, garment_type)
            snug = self.snug(outfit, garment_type)
            snug_notes[garment_type] = (len(snug.history), snug.seconds,
                                        float(np.mean(snug.history[:5])) if snug.history else float("nan"),
                                        float(np.mean(snug.history[-5:])) if snug.history else float("nan"))
            snug_positions, snug_ms = snug.rollout(case.motion, case.scene.initial_positions)
            methods = [
                ("skinning only", skinning_rollout(outfit, garment_type)),
                ("SNUG-like pose MLP", Rollout({garment_type: snug_positions}, snug_ms)),
                ("HOOD-like topology graph (short)", rollout_network(hood, outfit, [garment_type], topology=True)),
                ("ours, same short budget", rollout_network(ours_short, outfit, [garment_type])),
                ("ours (checkpoint)", rollout_network(self.ours, outfit, [garment_type])),
                ("ours + global opt", rollout_network(self.ours, outfit, [garment_type],
                                                      make_optimizer(config.global_opt, outfit, [garment_type]))),
            ]
            if self.newton:
                methods.append(("newton Style3D 1x5", newton_rollout(outfit, [garment_type])))
            methods.append(("reference solver", Rollout({garment_type: reference},
                                                        self._reference_ms[case.scene.name])))
            for method, rollout in methods:
                rows.append(score_rollout(case, rollout.positions[garment_type], reference, method, rollout.ms))
        return rows, snug_notes

    def pair_outfit(self) -> OutfitCase | None:
        return next((outfit for outfit in self.outfits if len(outfit.garments) > 1), None)

    def table_six(self) -> list[Row]:
        outfit = self.pair_outfit()
        if outfit is None:
            return []
        names = [case.garment_type for case in outfit.garments]
        references = {name: self.reference(outfit, name) for name in names}
        full = self.config.global_opt
        variants = [("full", full), ("w/o E_spat", full.without("spatial")), ("w/o E_temp", full.without("temporal")),
                    ("w/o E_sep", full.without("separation")), ("w/o all (network only)", full.without("all"))]
        rows = []
        for label, config in tqdm(variants, desc="Table VI", disable=not self.progress):
            optimizer = make_optimizer(config, outfit, names)
            rollout = rollout_network(self.ours, outfit, names, optimizer)
            scored = [score_rollout(outfit.garment(name), rollout.positions[name], references[name], label,
                                    rollout.ms) for name in names]
            crossing = {}
            for outer, inner in optimizer.layers:
                rows_over = optimizer.separation_vertices(outer, inner)
                crossing = {"cross %": layer_crossing(rollout.positions[outer], rollout.positions[inner],
                                                      outfit.garment(inner).scene.faces, rows_over),
                            "opt ms": rollout.optimiser_ms}
            mean = mean_rows(scored)[0]
            mean.garment, mean.extra, mean.ms = "+".join(names), crossing, rollout.ms
            mean.vertices = sum(row.vertices for row in scored)
            rows.append(mean)
        return rows

    def generalisation(self) -> list[Row]:
        config = self.config
        base = self.outfits[0]
        garment_type = "tshirt" if any(c.garment_type == "tshirt" for c in base.garments) else base.garments[0].garment_type
        material = base.garment(garment_type).scene.material
        clip = base.clip
        variants = [(f"size {name}", custom_avatar(self.anny, name, garment_type, size=size, material=material))
                    for name, size in config.sizes]
        variants += [(f"body {name}", custom_avatar(self.anny, name, garment_type, phenotype=dict(values),
                                                     material=material)) for name, values in config.shapes]
        rows = []
        for label, avatar in tqdm(variants, desc="generalisation", disable=not self.progress):
            outfit = outfit_case(label, avatar, clip, config.generalisation_frames, config.generalisation_budget)
            case = outfit.garment(garment_type)
            reference = self.reference(outfit, garment_type)
            for method, rollout in (("skinning only", skinning_rollout(outfit, garment_type)),
                                    ("ours (checkpoint)", rollout_network(self.ours, outfit, [garment_type])),
                                    ("reference solver", Rollout({garment_type: reference},
                                                                 self._reference_ms[case.scene.name]))):
                row = score_rollout(case, rollout.positions[garment_type], reference, method, rollout.ms)
                row.garment = label
                rows.append(row)
        return rows

    def speed(self) -> list[dict]:
        """ms/frame of T-shirt + pants at each total budget (ε_g where the budget matches Table I's)."""
        outfit = self.pair_outfit()
        if outfit is None:
            return []
        config = self.config
        names = [case.garment_type for case in outfit.garments]
        entries = []
        for budget in tqdm(config.speed_budgets, desc="speed", disable=not self.progress):
            same = budget == config.vertex_budget * len(names)
            case = outfit if same else outfit_case(outfit.label, outfit.source, outfit.clip, config.speed_frames,
                                                   budget // len(names))
            frames = None if same else config.speed_frames + 1
            entry = {"vertices": sum(c.scene.vertex_count for c in case.garments)}
            ours = rollout_network(self.ours, case, names, frames=frames)
            refined = rollout_network(self.ours, case, names, make_optimizer(config.global_opt, case, names),
                                      frames=frames)
            entry.update(ours=ours.ms, ours_global=refined.ms)
            rollouts = {"ours": ours, "ours_global": refined}
            if self.newton:
                rollouts["newton"] = newton_rollout(case, names, frames)
                entry["newton"] = rollouts["newton"].ms
            if same:
                for key, rollout in rollouts.items():
                    entry[f"eps_g {key}"] = float(np.mean([
                        score_rollout(case.garment(name), rollout.positions[name], self.reference(case, name), key,
                                      rollout.ms).eps_g for name in names]))
            entries.append(entry)
        return entries

    def sweep(self) -> list[dict]:
        """Accuracy vs time on the first Table I garment: checkpoint knobs and short-trained variants."""
        config = self.config
        outfit = self.outfits[0]
        garment_type = outfit.garments[-1].garment_type
        case = outfit.garment(garment_type)
        reference = self.reference(outfit, garment_type)
        features = self.checkpoint["feature_config"]
        runs = [("K", str(k), lambda k=k: rollout_network(load_dynamics(self.checkpoint, k=k), outfit, [garment_type]))
                for k in config.sweep_k]
        runs += [("coarse ratio", f"{ratio:g}", lambda ratio=ratio: rollout_network(
            load_dynamics(self.checkpoint, coarse_ratio=ratio), outfit, [garment_type]))
            for ratio in config.sweep_coarse_ratio]
        runs += [("rebuild every", str(every), lambda every=every: rollout_network(
            load_dynamics(self.checkpoint, rebuild_every=every), outfit, [garment_type]))
            for every in config.sweep_rebuild]
        runs += [("global-opt iterations", str(count), lambda count=count: rollout_network(
            self.ours, outfit, [garment_type],
            make_optimizer(replace(config.global_opt, iterations=count), outfit, [garment_type])))
            for count in config.sweep_global_iterations]
        runs += [("tether slack", f"{100 * slack:g} cm", lambda slack=slack: rollout_network(
            load_dynamics(self.checkpoint, projection=Projection(tether_slack=slack)), outfit, [garment_type]))
            for slack in config.sweep_tether_slack]
        shipped = self.ours.model.config
        runs += [("trained (short)", f"default {shipped.coarse.latent}/{shipped.fine.latent}",
                  lambda: rollout_network(ClothDynamics(self.short_trained(
                      "ours-short", shipped, False, config.graph_minutes)), outfit, [garment_type]))]
        runs += [("trained (short)", label, lambda model=model, label=label: rollout_network(ClothDynamics(
            self.short_trained(label, model, False, config.variant_minutes)), outfit, [garment_type]))
            for label, model in config.sweep_variants]
        points = []
        for knob, value, run in tqdm(runs, desc="sweep", disable=not self.progress):
            rollout = run()
            row = score_rollout(case, rollout.positions[garment_type], reference, knob, rollout.ms)
            points.append({"knob": knob, "value": value, "eps_g": row.eps_g, "eps_c": row.eps_c, "ms": row.ms,
                           "eps_e": row.eps_e})
        self.log(f"sweep garment: {case.scene.name} ({case.scene.vertex_count} vertices); checkpoint features "
                 f"k={features['k']} coarse_ratio={features['coarse_ratio']} rebuild_every={features['rebuild_every']}")
        return points


def report(bench: DynamicsBench, out: Path, checkpoint_name: str = "") -> dict:
    """Run every table of a bench, print them, write the PNGs; returns the results (rows and points)."""
    started = time.perf_counter()
    checkpoint, config, held = bench.checkpoint, bench.config, bench.held_out
    print(f"checkpoint {checkpoint_name}: {checkpoint.get('parameters', '?')} parameters, stage "
          f"{checkpoint.get('stage', '?')}, step {checkpoint.get('step', '?')}; held out ({held.source}): clips "
          f"{', '.join(held.clips)}, subject seeds from {held.seeds[0]}")
    print(f"reference: ours {describe(config.reference)}; eps_c = GAPS (% of garment vertices inside the body); "
          f"garments at ~{config.vertex_budget} vertices, {config.frames} clip frames at 30 fps; "
          f"torch threads {torch.get_num_threads()}, garments stepped {bench.ours.garment_threads} at once")
    for outfit in bench.outfits:
        print(f"  {outfit.label} on {outfit.clip}: " + ", ".join(
            f"{case.garment_type} {case.scene.vertex_count} v ({case.scene.material.name})" for case in outfit.garments))
    rows, snug_notes = bench.table_one()
    print()
    print(format_rows(rows + mean_rows(rows), "Table I analogue (held-out sequences)"))
    print(f"budgets: SNUG-like per garment <= {config.snug.steps} steps / {config.snug.minutes:g} min on "
          f"{config.snug_frames} frames of each training clip ({', '.join(held.training_clips)}); HOOD-like and "
          f"ours-short: <= {config.graph_steps} steps / {config.graph_minutes:g} min on {config.training_sequences} "
          f"recipe sequences x {config.training_frames} frames; the checkpoint: {checkpoint.get('step', '?')} steps, "
          f"{float(checkpoint.get('seconds', float('nan'))) / 60:.0f} min")
    for garment, (steps, seconds, first, last) in snug_notes.items():
        print(f"  SNUG-like {garment}: {steps} steps in {seconds:.0f} s, loss {first:.3f} -> {last:.3f} J/kg")
    six = bench.table_six()
    if six:
        print()
        print(format_rows(six, "Table VI analogue: global optimisation ablation (T-shirt + pants together; "
                               "cross % = T-shirt vertices over the pants that are inside them)",
                          ("cross %", "opt ms")))
    general = bench.generalisation()
    print()
    print(format_rows(general, f"Generalisation: the checkpoint on unseen garment sizes and body shapes "
                               f"(~{config.generalisation_budget} vertices, {config.generalisation_frames} frames)"))
    speed = bench.speed()
    if speed:
        print()
        print(format_speed(speed, "Speed: T-shirt + pants together (eps_g in mm where the reference exists; "
                                  "30 fps = 33.3 ms)"))
        scored = [entry for entry in speed if "eps_g newton" in entry]
        for entry in scored:
            verdict = "no worse than" if entry["eps_g ours"] <= entry["eps_g newton"] else "worse than"
            print(f"  at {entry['vertices']} vertices ours' eps_g {entry['eps_g ours']:.2f} mm is {verdict} newton's "
                  f"{entry['eps_g newton']:.2f} mm; ours is {entry['newton'] / entry['ours']:.2f}x newton's speed")
        closest = min(speed, key=lambda entry: abs(entry["vertices"] - 8000))
        print(f"  goal >= 30 fps at ~8k vertices: {1000.0 / closest['ours']:.1f} fps at {closest['vertices']} vertices "
              f"({'met' if closest['ours'] <= 1000.0 / 30.0 else 'not met'})")
    points = bench.sweep()
    print()
    print(format_sweep(points, "Accuracy vs time (knobs of the checkpoint; 'trained (short)' = short-budget "
                               "retrainings)"))
    pareto = plot_pareto(points, out / "dynamics_pareto.png", "dynamics: accuracy vs time")
    table = plot_table(rows, speed, out / "dynamics.png")
    print(f"\nwrote {table} and {pareto}; tables took {(time.perf_counter() - started) / 60:.1f} min, of which the "
          f"reference solver {bench.reference_computed_s / 60:.1f} min (another "
          f"{bench.reference_cached_s / 60:.1f} min of "
          f"reference rollouts came from the cache)")
    return {"table1": rows, "table6": six, "generalisation": general, "speed": speed, "sweep": points}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cha bench dynamics", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny smoke-test sizes (about a minute)")
    parser.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT), help="dynamics checkpoint")
    parser.add_argument("--out", default="out/bench", help="PNG and cache folder")
    parser.add_argument("--no-newton", action="store_true", help="leave out the newton Style3D rows")
    parser.add_argument("--no-cache", action="store_true", help="recompute references and baselines")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--garment-threads", type=int, default=2,
                        help="garments the checkpoint steps at once, each on its own thread (2: the 2 cores)")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    torch.set_num_threads(max(1, args.threads))
    path = Path(args.checkpoint)
    if not path.exists():
        print(f"no checkpoint at {path}: train one with `cha train dynamics`", file=sys.stderr)
        return 2
    checkpoint = torch.load(path, map_location="cpu", weights_only=False)
    newton = not args.no_newton
    if newton:
        import importlib.util

        newton = importlib.util.find_spec("newton") is not None
        if not newton:
            print("newton is not installed: no newton rows", file=sys.stderr)
    out = Path(args.out)
    cache = ResultCache(None if args.no_cache else out / "cache")
    started = time.perf_counter()
    bench = DynamicsBench(checkpoint, QUICK if args.quick else BenchConfig(), cache, newton, not args.no_progress,
                          garment_threads=args.garment_threads)
    report(bench, out, str(path))
    print(f"cha bench dynamics{' --quick' if args.quick else ''}: {(time.perf_counter() - started) / 60:.1f} min in all")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
