//! GeoTIFF through GDAL.

use std::path::{Path, PathBuf};

use gdal::raster::{Buffer, GdalType, RasterCreationOptions};
use gdal::{Dataset, DriverManager};

use crate::raster::{GeoTransform, Raster};

/// Why a raster file could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum RasterFileError {
    /// No file at the path.
    #[error("raster {path} does not exist")]
    Missing {
        /// The path.
        path: PathBuf,
    },
    /// GDAL could not open or read it.
    #[error("raster {path} is unreadable: {reason}")]
    Unreadable {
        /// The path.
        path: PathBuf,
        /// GDAL's message.
        reason: String,
    },
    /// Not a single north-up grid with square pixels.
    #[error("raster {path}: {reason}")]
    Unsupported {
        /// The path.
        path: PathBuf,
        /// What is not supported.
        reason: String,
    },
    /// GDAL could not write it.
    #[error("cannot write raster {path}: {reason}")]
    Write {
        /// The path.
        path: PathBuf,
        /// GDAL's message.
        reason: String,
    },
}

/// The most pixels a raster may have (2^30, 32768 x 32768): 4 GiB as the
/// heights' f32, a sixth of this machine class's memory. A larger image is
/// refused before anything is read, so a wrong file (or a whole country's
/// orthophoto) gives an error rather than an out-of-memory kill.
pub const MAX_RASTER_PIXELS: usize = 1 << 30;

/// Reads band 1 of a GeoTIFF (or any GDAL raster), converted to `T`; refuses
/// one of more than [`MAX_RASTER_PIXELS`].
pub fn read_geotiff<T: GdalType + Copy>(path: &Path) -> Result<Raster<T>, RasterFileError> {
    if !path.exists() {
        return Err(RasterFileError::Missing { path: path.into() });
    }
    let unreadable = |e: gdal::errors::GdalError| RasterFileError::Unreadable {
        path: path.into(),
        reason: e.to_string(),
    };
    let ds = Dataset::open(path).map_err(unreadable)?;
    if ds.raster_count() < 1 {
        return Err(RasterFileError::Unsupported {
            path: path.into(),
            reason: "no raster band".into(),
        });
    }
    let gt = ds.geo_transform().map_err(unreadable)?;
    let geo = GeoTransform::from_gdal(gt).ok_or_else(|| RasterFileError::Unsupported {
        path: path.into(),
        reason: format!("geo-transform {gt:?} is not north-up with square pixels"),
    })?;
    let crs_wkt = ds.projection();
    if crs_wkt.is_empty() {
        return Err(RasterFileError::Unsupported {
            path: path.into(),
            reason: "no coordinate reference system".into(),
        });
    }
    let band = ds.rasterband(1).map_err(unreadable)?;
    let (width, height) = band.size();
    if width.saturating_mul(height) > MAX_RASTER_PIXELS {
        return Err(RasterFileError::Unsupported {
            path: path.into(),
            reason: format!(
                "{width} x {height} pixels is more than {MAX_RASTER_PIXELS} (2^30): crop it to the flight's area (gdal_translate -projwin)"
            ),
        });
    }
    let buffer = band.read_band_as::<T>().map_err(unreadable)?;
    let (_, data) = buffer.into_shape_and_vec();
    Ok(Raster {
        width,
        height,
        data,
        geo,
        crs_wkt,
    })
}

/// Writes a raster as a DEFLATE-compressed, tiled GeoTIFF.
pub fn write_geotiff<T: GdalType + Copy>(
    path: &Path,
    raster: &Raster<T>,
) -> Result<(), RasterFileError> {
    let fail = |e: gdal::errors::GdalError| RasterFileError::Write {
        path: path.into(),
        reason: e.to_string(),
    };
    let driver = DriverManager::get_driver_by_name("GTiff").map_err(fail)?;
    let options =
        RasterCreationOptions::from_iter(["COMPRESS=DEFLATE", "TILED=YES", "BIGTIFF=IF_SAFER"]);
    let mut ds = driver
        .create_with_band_type_with_options::<T, _>(path, raster.width, raster.height, 1, &options)
        .map_err(fail)?;
    ds.set_geo_transform(&raster.geo.to_gdal()).map_err(fail)?;
    ds.set_projection(&raster.crs_wkt).map_err(fail)?;
    let mut band = ds.rasterband(1).map_err(fail)?;
    let mut buffer = Buffer::new((raster.width, raster.height), raster.data.clone());
    band.write((0, 0), (raster.width, raster.height), &mut buffer)
        .map_err(fail)?;
    Ok(())
}

/// WKT of an EPSG code (for generated worlds).
pub(crate) fn epsg_wkt(code: u32) -> Result<String, String> {
    gdal::spatial_ref::SpatialRef::from_epsg(code)
        .and_then(|s| s.to_wkt())
        .map_err(|e| e.to_string())
}

/// True when two WKT strings describe the same CRS.
pub(crate) fn same_crs(a: &str, b: &str) -> bool {
    if a == b {
        return true;
    }
    match (
        gdal::spatial_ref::SpatialRef::from_wkt(a),
        gdal::spatial_ref::SpatialRef::from_wkt(b),
    ) {
        (Ok(x), Ok(y)) => x == y,
        _ => false,
    }
}
