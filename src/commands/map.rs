//! `safepicking map`: one pile scanned by the simulated wrist camera and
//! mapped (issue 17), shown against the simulator's truth.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, Result};
use clap::Args;
use fleet::perception::{MappedPerceiver, VISIBLE_PIXELS};
use mapping::DetectorNoise;
use sim::camera::DepthNoise;
use sim::perception::{Perceiver, Perception, Scene};
use sim::{EnvConfig, Environment, PickingEnv, PileSource};

use crate::commands::common::*;

#[derive(Args)]
pub(crate) struct MapArgs {
    #[command(flatten)]
    scan: ScanArgs,
    /// A perfect camera and detector (no depth noise, no missed objects).
    #[arg(long)]
    perfect: bool,
    #[command(flatten)]
    objects: ObjectsArg,
    /// Write what was found (per object: estimated and true pose, errors) as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Write the true and the mapped heightmap of the bin side by side here (PNG).
    #[arg(long)]
    png: Option<PathBuf>,
}

pub(crate) fn map(a: MapArgs) -> Result<()> {
    let mut cfg = a.scan.scan_config()?;
    let set = a.objects.load()?;
    let seed = a.scan.seed;
    if a.perfect {
        cfg.depth_noise = None;
        cfg.detector = DetectorNoise::perfect();
    }
    let noise = cfg.depth_noise.unwrap_or(DepthNoise {
        base: 0.0,
        quadratic: 0.0,
        dropout: 0.0,
    });
    eprintln!(
        "mapping pile {} from {} views of {} x {} pixels (depth noise {:.1} mm + {:.4} z^2, {:.0} % drop-outs; detector misses {:.0} %)",
        seed,
        cfg.views,
        cfg.intrinsics.width,
        cfg.intrinsics.height,
        1000.0 * noise.base,
        noise.quadratic,
        100.0 * noise.dropout,
        100.0 * cfg.detector.miss
    );
    let pcfg = sim::pile::PileConfig::default();
    let pile = sim::pile::generate_pile(&set, seed, &pcfg)?;
    let perceiver = Arc::new(MappedPerceiver::new(&set, cfg));
    // The episode's target, as an evaluation would pick it; the map is
    // made by the environment's reset (or directly when no episode starts).
    let env_cfg = EnvConfig {
        perception: Perception(Some(perceiver.clone())),
        ..EnvConfig::default()
    };
    let mut env = PickingEnv::new(PileSource::Generate(set.clone(), pcfg), env_cfg)?;
    let target = match env.reset(seed) {
        Ok(_) => Some(env.episode_info().context("episode started")?.target),
        Err(e) => {
            eprintln!("pile {}: no episode ({e}); the map without a target", seed);
            None
        }
    };
    let (world, handles) = sim::pile::spawn_pile(&set, &pile.objects, sim::pile::Spawn::Asleep);
    let colliders: Vec<_> = handles.iter().map(|h| h.1).collect();
    let classes: Vec<usize> = pile.objects.iter().map(|o| o.class as usize).collect();
    if perceiver.pile(seed).is_none() {
        perceiver.perceive(&Scene {
            world: &world,
            colliders: &colliders,
            classes: &classes,
            target: target.unwrap_or(0),
            seed,
        })?;
    }
    let mapped = perceiver.pile(seed).context("the pile was mapped")?;
    let models = perceiver.models();
    let q = &mapped.quality;

    println!(
        "pile {}: {} objects, {} visible (>= {VISIBLE_PIXELS} pixels in a view), {} detected, {} mapped, {} replaced by their model, {} split; {:.2} s",
        seed,
        pile.objects.len(),
        q.visible,
        q.detected,
        q.mapped,
        q.replaced,
        q.split,
        q.seconds
    );
    println!("\n| mapped | class | pile object | views | replaced | margin | estimated xyz (m) | true xyz (m) | ADD (m) | ADD-S (m) |");
    println!("|---|---|---|---|---|---|---|---|---|---|");
    let mut rows = Vec::new();
    for (i, o) in mapped.objects.iter().enumerate() {
        let truth = o.truth.map(|t| pile.objects[t].isometry().cast::<f64>());
        let errors = match (o.pose, truth, models.get(o.class)) {
            (Some(p), Some(t), Some(m)) => Some((m.add(&t, &p), m.add_s(&t, &p))),
            _ => None,
        };
        let xyz = |p: Option<rapier3d::na::Isometry3<f64>>| {
            p.map_or("-".to_string(), |p| {
                let t = p.translation.vector;
                format!("{:.3}, {:.3}, {:.3}", t.x, t.y, t.z)
            })
        };
        let f = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.4}"));
        let symmetric = models.get(o.class).is_some_and(|m| m.symmetric);
        println!(
            "| {i} | {}{} | {} | {} | {} | {} | {} | {} | {} | {} |",
            set.classes()[o.class].name,
            if symmetric { " (symmetric)" } else { "" },
            o.truth.map_or("-".into(), |t| t.to_string()),
            o.views,
            if o.replaced { "yes" } else { "no" },
            o.margin.map_or("-".into(), |m| if m.is_finite() {
                format!("{m:.3}")
            } else {
                "none disagrees".into()
            }),
            xyz(o.pose),
            xyz(truth),
            f(errors.map(|e| e.0)),
            f(errors.map(|e| e.1)),
        );
        rows.push(serde_json::json!({
            "class": set.classes()[o.class].name,
            "pile_object": o.truth,
            "views": o.views,
            "replaced": o.replaced,
            // null without an estimate or without a disagreeing hypothesis
            "margin": o.margin.filter(|m| m.is_finite()),
            "symmetric": symmetric,
            "estimated_pose": o.pose.map(pose7),
            "true_pose": truth.map(pose7),
            "add": errors.map(|e| e.0),
            "add_s": errors.map(|e| e.1),
            "cells": o.surface.len(),
        }));
    }
    let target_mapped = target.and_then(|t| mapped.find(t));
    let grasp = target_mapped.and_then(|o| mapped.grasp_point(o));
    match (target, target_mapped, grasp) {
        (Some(t), Some(o), Some((p, n))) => println!(
            "\ntarget: pile object {t}, mapped object {o}; grasp point ({:.3}, {:.3}, {:.3}) m, normal ({:.2}, {:.2}, {:.2})",
            p.x, p.y, p.z, n.x, n.y, n.z
        ),
        (Some(t), _, _) => println!("\ntarget: pile object {t}, not found in the map"),
        _ => {}
    }

    // The bin's heightmap: the simulator's against the map's.
    let (size, res) = (128usize, 0.004f32);
    let truth = sim::observation::render_heightmap(&world, &colliders, None, [0.5, 0.0], size, res);
    let (heights, owner) = mapped.heightmap([0.5, 0.0], size, res as f64);
    let object_pixels: Vec<usize> = (0..size * size).filter(|i| truth[*i] > 0.01).collect();
    let errors: Vec<f32> = object_pixels
        .iter()
        .map(|i| (heights[*i] - truth[*i]).abs())
        .collect();
    let mean_error = errors.iter().sum::<f32>() / errors.len().max(1) as f32;
    let within = errors.iter().filter(|e| **e <= 0.015).count() as f32 / errors.len().max(1) as f32;
    println!(
        "heightmap of the bin ({size} x {size}, {} mm pixels) against the simulator's over {} object pixels: mean error {:.1} mm, {:.1} % within 1.5 cm",
        1000.0 * res,
        object_pixels.len(),
        1000.0 * mean_error,
        100.0 * within
    );
    if let Some(path) = &a.png {
        fleet::plot::heightmaps(
            path,
            size,
            &[
                fleet::plot::HeightmapPanel {
                    title: "simulator",
                    heights: &truth[..size * size],
                    owner: None,
                },
                fleet::plot::HeightmapPanel {
                    title: "map (colour: mapped object)",
                    heights: &heights,
                    owner: Some(&owner),
                },
            ],
        )?;
        println!("wrote {}", path.display());
    }
    if let Some(path) = &a.json {
        let v = serde_json::json!({
            "seed": seed,
            "object_set": set.name(),
            "views": a.scan.views,
            "quality": q,
            "target": target,
            "target_mapped": target_mapped,
            "grasp_point": grasp.map(|(p, _)| [p.x, p.y, p.z]),
            "grasp_normal": grasp.map(|(_, n)| [n.x, n.y, n.z]),
            "heightmap_mean_error": mean_error,
            "heightmap_within_15mm": within,
            "objects": rows,
        });
        std::fs::write(path, serde_json::to_string_pretty(&v)?)
            .with_context(|| format!("writing {}", path.display()))?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

/// x, y, z and the quaternion (x, y, z, w).
fn pose7(p: rapier3d::na::Isometry3<f64>) -> [f64; 7] {
    let t = p.translation.vector;
    let q = p.rotation.quaternion();
    [t.x, t.y, t.z, q.i, q.j, q.k, q.w]
}
