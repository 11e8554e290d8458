//! From the world's local metres to its CRS and to WGS 84, through GDAL's
//! OSR (PROJ), never a hand-written projection.
//!
//! Local `(x, y)` are the CRS's easting and northing minus `local_origin`
//! (`world.json`); `z` is the height model's height in metres and passes
//! through unchanged, so a WGS 84 altitude is in the height model's vertical
//! datum (orthometric for SRTM and Copernicus DEMs, as MAVLink's `alt` wants).

use gdal::spatial_ref::{AxisMappingStrategy, CoordTransform, SpatialRef};

/// Why a CRS could not be used.
#[derive(Debug, thiserror::Error)]
pub enum GeoError {
    /// The CRS text is neither `EPSG:NNNN` nor WKT that GDAL reads.
    #[error("CRS {crs:?} is not understood by GDAL: {reason}")]
    BadCrs {
        /// The text as given.
        crs: String,
        /// GDAL's message.
        reason: String,
    },
    /// PROJ could not set up or carry out the transformation.
    #[error("cannot transform between {crs:?} and WGS 84: {reason}")]
    Transform {
        /// The world's CRS.
        crs: String,
        /// PROJ's message.
        reason: String,
    },
}

/// The `world.json` form of a CRS given as WKT: `EPSG:NNNN` where GDAL
/// identifies an EPSG code for it, the WKT itself otherwise.
pub fn crs_label(wkt: &str) -> String {
    let Ok(mut srs) = SpatialRef::from_wkt(wkt) else {
        return wkt.to_string();
    };
    if srs.auth_code().is_err() {
        let _ = srs.auto_identify_epsg();
    }
    match (srs.auth_name(), srs.auth_code()) {
        (Some(name), Ok(code)) if name.eq_ignore_ascii_case("EPSG") => format!("EPSG:{code}"),
        _ => wkt.to_string(),
    }
}

/// A spatial reference from `EPSG:NNNN` or WKT, in easting-northing
/// (longitude-latitude) axis order.
pub fn spatial_ref(crs: &str) -> Result<SpatialRef, GeoError> {
    let bad = |e: gdal::errors::GdalError| GeoError::BadCrs {
        crs: crs.to_string(),
        reason: e.to_string(),
    };
    let mut srs = match crs.strip_prefix("EPSG:") {
        Some(code) => {
            let code: u32 = code.trim().parse().map_err(|_| GeoError::BadCrs {
                crs: crs.to_string(),
                reason: "the EPSG code is not a number".into(),
            })?;
            SpatialRef::from_epsg(code).map_err(bad)?
        }
        None => SpatialRef::from_definition(crs).map_err(bad)?,
    };
    srs.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
    Ok(srs)
}

/// Converts local metres to WGS 84 and back for one world.
pub struct GeoFrame {
    crs: String,
    origin: [f64; 2],
    to_wgs84: CoordTransform,
    from_wgs84: CoordTransform,
}

impl GeoFrame {
    /// The frame of a world whose CRS is `crs` (`EPSG:NNNN` or WKT) and whose
    /// local (0, 0) is `local_origin` in that CRS.
    pub fn new(crs: &str, local_origin: [f64; 2]) -> Result<Self, GeoError> {
        let world = spatial_ref(crs)?;
        let wgs84 = spatial_ref("EPSG:4326")?;
        let fail = |e: gdal::errors::GdalError| GeoError::Transform {
            crs: crs.to_string(),
            reason: e.to_string(),
        };
        Ok(Self {
            crs: crs.to_string(),
            origin: local_origin,
            to_wgs84: CoordTransform::new(&world, &wgs84).map_err(fail)?,
            from_wgs84: CoordTransform::new(&wgs84, &world).map_err(fail)?,
        })
    }

    /// `(lat, lon, alt)` in degrees and metres of local `(x, y, z)`.
    pub fn to_wgs84(&self, x: f64, y: f64, z: f64) -> Result<(f64, f64, f64), GeoError> {
        let (mut e, mut n, mut h) = ([x + self.origin[0]], [y + self.origin[1]], [0.0]);
        self.to_wgs84
            .transform_coords(&mut e, &mut n, &mut h)
            .map_err(|err| self.fail(err))?;
        Ok((n[0], e[0], z))
    }

    /// Local `(x, y, z)` of WGS 84 `(lat, lon, alt)`.
    pub fn from_wgs84(&self, lat: f64, lon: f64, alt: f64) -> Result<(f64, f64, f64), GeoError> {
        let (mut lo, mut la, mut h) = ([lon], [lat], [0.0]);
        self.from_wgs84
            .transform_coords(&mut lo, &mut la, &mut h)
            .map_err(|err| self.fail(err))?;
        Ok((lo[0] - self.origin[0], la[0] - self.origin[1], alt))
    }

    fn fail(&self, err: gdal::errors::GdalError) -> GeoError {
        GeoError::Transform {
            crs: self.crs.clone(),
            reason: err.to_string(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utm_33n_round_trip_and_known_point() {
        // UTM 33N: central meridian 15 E, false easting 500 km; on the
        // equator at the central meridian northing is 0.
        let frame = GeoFrame::new("EPSG:32633", [500_000.0, 0.0]).unwrap();
        let (lat, lon, alt) = frame.to_wgs84(0.0, 0.0, 42.0).unwrap();
        // 1e-9 degree is 0.1 mm: far below PROJ's own error.
        assert!(lat.abs() < 1e-9 && (lon - 15.0).abs() < 1e-9 && alt == 42.0);
        let (x, y, _) = frame.from_wgs84(52.7, 13.2, 0.0).unwrap();
        let (lat2, lon2, _) = frame.to_wgs84(x, y, 0.0).unwrap();
        // A round trip through PROJ's UTM is good to micrometres.
        assert!((lat2 - 52.7).abs() < 1e-10 && (lon2 - 13.2).abs() < 1e-10);
    }

    #[test]
    fn labels_an_epsg_crs_and_rejects_junk() {
        let wkt = SpatialRef::from_epsg(32633).unwrap().to_wkt().unwrap();
        assert_eq!(crs_label(&wkt), "EPSG:32633");
        assert!(matches!(
            GeoFrame::new("EPSG:notanumber", [0.0, 0.0]),
            Err(GeoError::BadCrs { .. })
        ));
        assert!(matches!(
            GeoFrame::new("not a crs at all", [0.0, 0.0]),
            Err(GeoError::BadCrs { .. })
        ));
    }
}
