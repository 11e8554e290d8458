//! The map database (paper sec. 2: feature points of the template image,
//! each lifted to a 3D landmark through the terrain map).
//!
//! [`MapDatabase::build`] detects features in the template orthophoto over
//! the observation areas, lifts each to `(x, y, z)` with `z` from the height
//! model, and sorts them into a grid of square cells, the spatial index that
//! [`MapDatabase::candidates`] uses to fetch the landmarks a frame can see.
//! [`matching::match_frame`] matches a frame's features to them.
//!
//! File format (little endian), version 2:
//!
//! ```text
//! "LDSTRMAP" | version u32 | detector u8 | family bytes u16 | reserved u8
//! | world fingerprint u64 | landmarks u64 | cell size f64 | grid x0, y0 f64
//! | nx, ny u32 | georef: local origin e, n f64 | template pixel f64
//! | lowest, highest height f64 | CRS length u32 | CRS (UTF-8)
//! | cell starts (nx*ny+1) u32 | landmarks (x, y, z f64,
//! response f32) | descriptors (landmarks * family bytes) | CRC-32 u32 of all before
//! ```
//!
//! Version 1 is the same without the georef block; it is still read (its
//! [`MapDatabase::georef`] is `None`). The georef ([`MapGeoref`]) lets a map
//! alone turn a fix into WGS 84 and pick a detection scale.
//!
//! The fingerprint ties a map to the world it was built from (CRC-32 of the
//! template and height rasters): loading a map against another world, a
//! truncated file or a file whose checksum does not match is an error that
//! says which.
#![deny(missing_docs)]

pub mod alignment;
mod database;
mod file;
pub mod matching;
pub mod refine;

pub use database::{Area, BuildOptions, Landmark, MapDatabase, MapGeoref};
pub use file::MapFileError;
pub use matching::{
    footprint, frame_correspondences, guided_radius, match_frame, match_frame_guided,
    match_frame_guided_counted, pixels_and_points, Correspondence, FrameMatchOptions, FrameMatches,
    GuidedMatcher, MatchFunnel,
};

use lodestar_world::World;

/// The fingerprint of a world: CRC-32 of its template and of its height model.
pub fn world_fingerprint(world: &World) -> u64 {
    let t = crc32fast::hash(&world.template.data);
    let mut h = crc32fast::Hasher::new();
    for v in &world.dem.data {
        h.update(&v.to_le_bytes());
    }
    ((h.finalize() as u64) << 32) | t as u64
}
