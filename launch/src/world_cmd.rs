//! `lodestar world generate|preview`: the default world and a look at it.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use lodestar_geometry::{CameraPose, PinholeCamera};
use lodestar_render::FrameRenderer;
use lodestar_world::generate::{generate_world, WorldSpec};
use lodestar_world::{read_geotiff, World};
use nalgebra::Vector3;

/// `lodestar world ...`
#[derive(Args)]
pub struct WorldArgs {
    #[command(subcommand)]
    command: WorldCommand,
}

#[derive(Subcommand)]
enum WorldCommand {
    /// Generate the default world (12 km x 12 km at 2 m per pixel) from a seed.
    Generate {
        /// The seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Output folder (world.json, dem.tif, template.tif, camera.tif).
        #[arg(long, default_value = "out/world")]
        out: PathBuf,
        /// Pixel size, m.
        #[arg(long, default_value_t = 2.0)]
        pixel: f64,
        /// Local extent `x0,y0,x1,y1`, m (default: 12 km around the default route).
        #[arg(long)]
        extent: Option<String>,
    },
    /// Make a world from your own GeoTIFFs: two orthophotos of the same grid
    /// (any numeric type; stretched to 8 bits) and a height model or a flat height.
    #[command(group(clap::ArgGroup::new("terrain").required(true).args(["dem", "flat_height"])))]
    Import {
        /// The map-side orthophoto.
        #[arg(long)]
        template: PathBuf,
        /// The camera-side orthophoto.
        #[arg(long)]
        camera: PathBuf,
        /// Height model (any CRS and resolution GDAL reads, heights in
        /// metres), warped bilinearly onto the orthophotos' grid.
        #[arg(
            long,
            conflicts_with = "flat_height",
            required_unless_present = "flat_height"
        )]
        dem: Option<PathBuf>,
        /// Flat terrain at this height, m (instead of a height model).
        #[arg(long)]
        flat_height: Option<f64>,
        /// Measure the camera side's shift against the template (phase
        /// correlation over cloud-free windows) and resample the camera side
        /// onto the template's pixels.
        #[arg(long)]
        coregister: bool,
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
    },
    /// Write a PNG with the template patch, the camera-side patch and the frame
    /// rendered from a nadir camera over local (x, y).
    Preview {
        /// The world folder.
        #[arg(long, default_value = "out/world")]
        world: PathBuf,
        /// Local x of the camera, m.
        #[arg(long, default_value_t = 1000.0)]
        x: f64,
        /// Local y of the camera, m.
        #[arg(long, default_value_t = 0.0)]
        y: f64,
        /// Height of the camera above the local origin's datum, m.
        #[arg(long, default_value_t = 1400.0)]
        altitude: f64,
        /// Output PNG.
        #[arg(long, default_value = "out/world/preview.png")]
        out: PathBuf,
    },
}

/// Runs the command.
pub fn run(args: &WorldArgs) -> Result<()> {
    match &args.command {
        WorldCommand::Generate {
            seed,
            out,
            pixel,
            extent,
        } => {
            let mut spec = WorldSpec {
                seed: *seed,
                pixel: *pixel,
                ..Default::default()
            };
            if let Some(text) = extent {
                let v: Vec<f64> = text
                    .split(',')
                    .map(|f| f.trim().parse::<f64>())
                    .collect::<Result<_, _>>()
                    .with_context(|| format!("--extent '{text}': expected x0,y0,x1,y1"))?;
                match v[..] {
                    [x0, y0, x1, y1] if x1 > x0 && y1 > y0 => spec.extent = (x0, y0, x1, y1),
                    _ => anyhow::bail!(
                        "--extent '{text}': expected x0,y0,x1,y1 with x0 < x1 and y0 < y1"
                    ),
                }
            }
            let bar = ProgressBar::new(5).with_style(
                ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} {msg}")
                    .expect("template")
                    .progress_chars("=> "),
            );
            bar.set_prefix("world");
            bar.set_message("terrain, land cover, two suns, clouds");
            let world = generate_world(&spec, &|done, _| bar.set_position(done as u64))
                .map_err(anyhow::Error::msg)?;
            bar.set_message("writing GeoTIFFs");
            world
                .save(out)
                .with_context(|| format!("writing the world to {}", out.display()))?;
            bar.set_position(5);
            bar.finish_and_clear();
            let (lo, hi) = world.height_range();
            eprintln!(
                "{}, heights {lo:.0} to {hi:.0} m, in {}",
                world.manifest.description,
                out.display()
            );
            Ok(())
        }
        WorldCommand::Import {
            template,
            camera,
            dem,
            flat_height,
            coregister,
            out,
        } => {
            let terrain = match (dem, flat_height) {
                (Some(path), None) => Terrain::Dem(path.clone()),
                (None, Some(h)) => Terrain::Flat(*h),
                _ => bail!("world import: give exactly one of --dem DEM.tif and --flat-height H"),
            };
            import_world(&ImportSpec {
                template: template.clone(),
                camera: camera.clone(),
                terrain,
                coregister: *coregister,
                out: out.clone(),
            })
        }
        WorldCommand::Preview {
            world,
            x,
            y,
            altitude,
            out,
        } => {
            let world = World::load(world)
                .with_context(|| format!("loading the world in {}", world.display()))?;
            let camera = PinholeCamera::new(554.0, 554.0, 320.0, 240.0);
            let renderer = FrameRenderer::new(&world, camera, 640, 480);
            let pose = CameraPose::looking_down(Vector3::new(*x, *y, *altitude), 0.0);
            let mut frame = vec![0u8; 640 * 480];
            renderer.render(&pose, &mut frame)?;
            // Orthophoto patches around the nadir point with the frame's ground sample distance.
            let ground = world.height(*x, *y).unwrap_or(0.0);
            let gsd = (altitude - ground) / camera.fx;
            let patch = |value: &dyn Fn(f64, f64) -> Option<f64>| -> Vec<u8> {
                let mut out = vec![0u8; 480 * 480];
                for r in 0..480 {
                    for c in 0..480 {
                        // Image x points east (heading 0), image y south.
                        let (px, py) = (x + (c as f64 - 240.0) * gsd, y - (r as f64 - 240.0) * gsd);
                        out[r * 480 + c] =
                            value(px, py).unwrap_or(0.0).round().clamp(0.0, 255.0) as u8;
                    }
                }
                out
            };
            let template = patch(&|a, b| world.template_value(a, b));
            let camera_side = patch(&|a, b| world.camera_value(a, b));
            let (w, h, data) = lodestar_plots::side_by_side(
                &[
                    (480, 480, &template),
                    (480, 480, &camera_side),
                    (640, 480, &frame),
                ],
                8,
            );
            if let Some(dir) = out.parent() {
                std::fs::create_dir_all(dir)?;
            }
            lodestar_plots::write_gray_png(out, w, h, &data)?;
            eprintln!(
                "wrote {} (template | camera side | rendered frame, {gsd:.2} m per pixel)",
                out.display()
            );
            Ok(())
        }
    }
}

/// Generates the default world (seed 1) into `dir` unless it is there already.
pub fn ensure_default_world(dir: &std::path::Path) -> Result<()> {
    if dir.join("world.json").exists() {
        return Ok(());
    }
    eprintln!(
        "lodestar: the world {} is missing; generating the default one",
        dir.display()
    );
    run(&WorldArgs {
        command: WorldCommand::Generate {
            seed: 1,
            out: dir.to_path_buf(),
            pixel: 2.0,
            extent: None,
        },
    })
}

/// The terrain of an imported world.
#[derive(Clone, Debug, PartialEq)]
pub enum Terrain {
    /// A height model file (any CRS GDAL reads).
    Dem(PathBuf),
    /// Flat at this height, m.
    Flat(f64),
}

/// What `lodestar world import` makes a world from.
#[derive(Clone, Debug, PartialEq)]
pub struct ImportSpec {
    /// Map-side orthophoto.
    pub template: PathBuf,
    /// Camera-side orthophoto.
    pub camera: PathBuf,
    /// Height model or flat height.
    pub terrain: Terrain,
    /// Co-register the camera side onto the template first.
    pub coregister: bool,
    /// Output folder.
    pub out: PathBuf,
}

/// `lodestar world import`: reads the orthophotos, co-registers them if
/// asked (printing the shift), warps the height model onto their grid
/// (reporting filled holes), and writes the world.
pub fn import_world(spec: &ImportSpec) -> Result<()> {
    let t = read_geotiff::<f32>(&spec.template)?;
    let mut c = read_geotiff::<f32>(&spec.camera)?;
    let mut description = format!(
        "imported: {} (map), {} (camera)",
        spec.template.display(),
        spec.camera.display()
    );
    if spec.coregister {
        let shift = lodestar_world::coregister::measure_shift(&t, &c).with_context(|| {
            format!(
                "co-registering {} onto {}",
                spec.camera.display(),
                spec.template.display()
            )
        })?;
        let (lo, hi) = shift.windows.iter().fold(
            ((f64::MAX, f64::MAX), (f64::MIN, f64::MIN)),
            |(lo, hi), w| {
                (
                    (lo.0.min(w.shift.0), lo.1.min(w.shift.1)),
                    (hi.0.max(w.shift.0), hi.1.max(w.shift.1)),
                )
            },
        );
        let (dx, dy) = shift.shift;
        eprintln!(
            "co-registration: the camera side is shifted by ({dx:+.2}, {dy:+.2}) px (col, row) against the template, \
             median of {} cloud-free {w} px windows (col {:+.2} to {:+.2}, row {:+.2} to {:+.2}); resampled onto the template's pixels",
            shift.windows.len(),
            lo.0,
            hi.0,
            lo.1,
            hi.1,
            w = lodestar_world::coregister::WINDOW,
        );
        c = lodestar_world::coregister::apply_shift(&c, shift.shift);
        description += &format!(", camera side co-registered by ({dx:+.2}, {dy:+.2}) px");
    }
    let world = match &spec.terrain {
        Terrain::Flat(h) => {
            description += &format!(", flat at {h} m");
            World::from_orthophotos(&t, &c, *h, &description)?
        }
        Terrain::Dem(path) => {
            let origin = World::orthophoto_origin(&t);
            let imported = lodestar_world::dem::import_dem(path, &t, origin)?;
            for hole in &imported.filled {
                eprintln!(
                    "height model {}: filled a no-data hole of {} posts around local x {:.0} m, y {:.0} m by interpolation",
                    path.display(),
                    hole.posts,
                    hole.local.0,
                    hole.local.1
                );
            }
            eprintln!(
                "height model {}: {:.1} x {:.1} m posts, warped (bilinear) onto {:.0} m posts in {}",
                path.display(),
                imported.source_spacing_m.0,
                imported.source_spacing_m.1,
                imported.dem.geo.pixel,
                lodestar_world::geo::crs_label(&t.crs_wkt)
            );
            description += &format!(", heights from {}", path.display());
            World::from_orthophotos_and_dem(&t, &c, imported.dem, &description)?
        }
    };
    world
        .save(&spec.out)
        .with_context(|| format!("writing the world to {}", spec.out.display()))?;
    let (x0, y0, x1, y1) = world.local_extent();
    let (lo, hi) = world.height_range();
    eprintln!(
        "wrote {} (local extent {x0:.0},{y0:.0} to {x1:.0},{y1:.0} m, heights {lo:.0} to {hi:.0} m, CRS {})",
        spec.out.display(),
        world.manifest.crs
    );
    Ok(())
}
