//! The world: a height model and two orthophotos of the same ground.
//!
//! The template orthophoto is what the map database is built from; the
//! camera-side orthophoto is what the on-board camera sees, because a map and
//! a camera never see the ground the same way (docs/design.md, Data). All three
//! rasters share one north-up grid and one projected CRS; the local world
//! frame (x east, y north, metres) is the CRS shifted by a local origin
//! stored beside the rasters in `world.json`.
//!
//! [`dem::import_dem`] warps a user's height model (any CRS) onto the
//! orthophotos' grid; [`coregister`] aligns the camera side to the template.
//!
//! [`World::load`] reads GeoTIFFs through GDAL, so users can bring their own;
//! [`generate::generate_world`] makes the default world from a seed.
#![deny(missing_docs)]

pub mod coregister;
pub mod dem;
pub mod generate;
pub mod geo;
mod io;
pub mod noise;
pub mod raster;
mod world;

pub use io::{read_geotiff, write_geotiff, RasterFileError};
pub use raster::{GeoTransform, Raster};
pub use world::{World, WorldError, WorldManifest};
