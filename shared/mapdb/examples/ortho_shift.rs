//! Each landmark's shift between the template and the camera-side orthophoto
//! (docs/accuracy.md, "Where the fixes' error comes from"):
//!
//! ```text
//! cargo run --release -p lodestar-mapdb --example ortho_shift -- WORLD_DIR MAP.ldmap > shift.csv
//! ```
//!
//! For every landmark, the template's patch around it (15 x 15 template
//! pixels) is compared by normalised cross-correlation with the camera
//! side's at every whole-pixel shift within 4 pixels, and the peak is placed
//! between pixels by a parabola on each axis. Prints `x,y,z,dx,dy,ncc` (local
//! metres; the shift in metres, where the camera side shows the template's
//! feature; the peak's correlation). Landmarks whose peak is on the search
//! window's edge, or whose patch leaves the rasters, are left out.

use std::path::Path;

use anyhow::{ensure, Context, Result};
use lodestar_mapdb::MapDatabase;
use lodestar_world::World;

/// Half the patch side, template pixels.
const HALF: i32 = 7;
/// Largest shift searched, template pixels.
const SEARCH: i32 = 4;

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    ensure!(args.len() == 3, "usage: ortho_shift WORLD_DIR MAP.ldmap");
    let world = World::load(Path::new(&args[1]))?;
    let map =
        MapDatabase::load(Path::new(&args[2]), None).with_context(|| format!("map {}", args[2]))?;
    let gsd = map.georef.as_ref().map_or(1.0, |g| g.template_gsd);
    println!("x,y,z,dx,dy,ncc");
    for l in &map.landmarks {
        if let Some((dx, dy, ncc)) = shift_at(&world, l.position.x, l.position.y, gsd) {
            let p = l.position;
            println!("{:.2},{:.2},{:.1},{dx:.3},{dy:.3},{ncc:.3}", p.x, p.y, p.z);
        }
    }
    Ok(())
}

/// The camera side's shift at local `(x, y)`, m, and the correlation peak.
fn shift_at(world: &World, x: f64, y: f64, gsd: f64) -> Option<(f64, f64, f64)> {
    let offsets: Vec<(i32, i32)> = (-HALF..=HALF)
        .flat_map(|j| (-HALF..=HALF).map(move |i| (i, j)))
        .collect();
    let at = |i: i32, j: i32| (x + i as f64 * gsd, y + j as f64 * gsd);
    let template: Vec<f64> = offsets
        .iter()
        .map(|&(i, j)| {
            let (u, v) = at(i, j);
            world.template_value(u, v)
        })
        .collect::<Option<_>>()?;
    let centred = |v: &[f64]| {
        let mean = v.iter().sum::<f64>() / v.len() as f64;
        let c: Vec<f64> = v.iter().map(|a| a - mean).collect();
        let norm = c.iter().map(|a| a * a).sum::<f64>().sqrt();
        (c, norm)
    };
    let (t, tn) = centred(&template);
    let side = (2 * SEARCH + 1) as usize;
    let mut score = vec![f64::NAN; side * side];
    for sj in -SEARCH..=SEARCH {
        for si in -SEARCH..=SEARCH {
            let camera: Option<Vec<f64>> = offsets
                .iter()
                .map(|&(i, j)| {
                    let (u, v) = at(i + si, j + sj);
                    world.camera_value(u, v)
                })
                .collect();
            let Some(camera) = camera else { continue };
            let (c, cn) = centred(&camera);
            let dot: f64 = t.iter().zip(&c).map(|(a, b)| a * b).sum();
            score[(sj + SEARCH) as usize * side + (si + SEARCH) as usize] = dot / (tn * cn);
        }
    }
    let (best, peak) = score
        .iter()
        .enumerate()
        .filter(|(_, s)| s.is_finite())
        .max_by(|a, b| a.1.total_cmp(b.1))?;
    let (bx, by) = (best % side, best / side);
    if bx == 0 || by == 0 || bx == side - 1 || by == side - 1 {
        return None;
    }
    let s = |i: usize, j: usize| score[j * side + i];
    // The parabola's vertex through three samples, in samples from the middle one.
    let vertex = |a: f64, b: f64, c: f64| {
        let d = a - 2.0 * b + c;
        if d.abs() < 1e-12 {
            0.0
        } else {
            0.5 * (a - c) / d
        }
    };
    let fx = vertex(s(bx - 1, by), *peak, s(bx + 1, by));
    let fy = vertex(s(bx, by - 1), *peak, s(bx, by + 1));
    let dx = (bx as f64 - SEARCH as f64 + fx) * gsd;
    let dy = (by as f64 - SEARCH as f64 + fy) * gsd;
    Some((dx, dy, *peak))
}
