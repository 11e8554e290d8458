//! A height model brought onto the orthophotos' grid: any CRS and resolution
//! in (an SRTM or Copernicus tile in EPSG:4326 is the usual case), a north-up
//! grid of posts over the orthophotos' extent in their CRS out, warped by
//! GDAL's warper with bilinear resampling (`gdal::raster::reproject`, exact
//! transformation: no approximation error). Heights pass through in metres.
//!
//! Before warping, the import checks what the warp would hide:
//! - the model must cover the orthophotos: every post's ground point must lie
//!   between the model's outermost post centres, else [`DemError::Uncovered`] says how much is
//!   missing (% of the area, metres in from which edge);
//! - no-data inside the area: a hole of at most [`MAX_FILLED_HOLE`] source
//!   posts across is filled by linear interpolation along its row and column
//!   (and listed in [`DemImport::filled`] for the caller to report); a larger
//!   one is refused with [`DemError::Hole`], naming where it is;
//! - a model without a CRS is refused ([`DemError::NoCrs`]).
//!
//! The post spacing is the model's finer spacing, in metres, rounded down to
//! a whole number of orthophoto pixels (at least one): never coarser than
//! the source, so that GDAL's bilinear kernel is not widened for
//! down-sampling and the result is plain bilinear interpolation of the
//! source posts. Post 0 sits on the orthophotos' north-west outer corner; the
//! last column and row may lie up to a post beyond the east and south edges
//! and take the height at the edge (their ground points are clamped onto it).

use std::path::{Path, PathBuf};

use gdal::raster::Buffer;
use gdal::spatial_ref::CoordTransform;
use gdal::{Dataset, DriverManager, GeoTransformEx};

use crate::geo::spatial_ref;
use crate::raster::{GeoTransform, Raster};

/// Largest no-data hole, in source posts across (either axis), that the
/// import fills by interpolation; larger holes are refused.
pub const MAX_FILLED_HOLE: usize = 4;

/// Why a height model could not be imported.
#[derive(Debug, thiserror::Error)]
pub enum DemError {
    /// No file, or GDAL cannot read it.
    #[error("height model {path}: {reason}")]
    Unreadable {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        reason: String,
    },
    /// The file has no coordinate reference system.
    #[error("height model {path} has no coordinate reference system: give it one (e.g. gdal_edit.py -a_srs EPSG:4326 {path})")]
    NoCrs {
        /// The file.
        path: PathBuf,
    },
    /// The model does not cover the orthophotos.
    #[error("height model {path} does not cover the orthophotos: {how}")]
    Uncovered {
        /// The file.
        path: PathBuf,
        /// Share of the orthophotos' area without height, %.
        percent: f64,
        /// How much is missing and where.
        how: String,
    },
    /// A no-data hole too large to fill lies inside the area.
    #[error("height model {path} has no data {where_} (a hole {cols} x {rows} posts across; holes up to {MAX_FILLED_HOLE} posts are filled, larger ones must be filled in the source, e.g. with gdal_fillnodata.py)")]
    Hole {
        /// The file.
        path: PathBuf,
        /// Where, in local metres and WGS 84.
        where_: String,
        /// The hole's centre, local metres.
        centre: (f64, f64),
        /// Hole width, source posts.
        cols: usize,
        /// Hole height, source posts.
        rows: usize,
    },
    /// GDAL failed while warping.
    #[error("height model {path}: warping onto the orthophotos' grid failed: {reason}")]
    Warp {
        /// The file.
        path: PathBuf,
        /// GDAL's message.
        reason: String,
    },
}

/// A no-data hole the import filled.
#[derive(Clone, Debug, PartialEq)]
pub struct FilledHole {
    /// Source posts filled.
    pub posts: usize,
    /// Its centre in local metres of the world (east, north of the origin).
    pub local: (f64, f64),
}

/// The height model on the orthophotos' grid.
#[derive(Clone, Debug)]
pub struct DemImport {
    /// Heights, m, on posts in the orthophotos' CRS.
    pub dem: Raster<f32>,
    /// Holes filled by interpolation.
    pub filled: Vec<FilledHole>,
    /// The source model's post spacing at the area's centre, m (x, y).
    pub source_spacing_m: (f64, f64),
}

/// Warps the height model in `path` onto a grid over `ortho`'s extent in
/// `ortho`'s CRS; `local_origin` (CRS easting, northing of local (0, 0))
/// only serves the messages, which speak local metres.
pub fn import_dem(
    path: &Path,
    ortho: &Raster<f32>,
    local_origin: [f64; 2],
) -> Result<DemImport, DemError> {
    let unreadable = |reason: String| DemError::Unreadable {
        path: path.into(),
        reason,
    };
    if !path.exists() {
        return Err(unreadable("no such file".into()));
    }
    let ds = Dataset::open(path).map_err(|e| unreadable(e.to_string()))?;
    let dem_wkt = ds.projection();
    if dem_wkt.trim().is_empty() {
        return Err(DemError::NoCrs { path: path.into() });
    }
    let band = ds.rasterband(1).map_err(|e| unreadable(e.to_string()))?;
    let (sw, sh) = band.size();
    let nodata = band.no_data_value();
    let gt = ds.geo_transform().map_err(|e| unreadable(e.to_string()))?;
    let inv = gt.invert().map_err(|e| unreadable(e.to_string()))?;
    let dem_srs = spatial_ref(&dem_wkt).map_err(|e| unreadable(e.to_string()))?;
    let ortho_srs = spatial_ref(&ortho.crs_wkt).map_err(|e| unreadable(e.to_string()))?;
    let to_dem =
        CoordTransform::new(&ortho_srs, &dem_srs).map_err(|e| unreadable(e.to_string()))?;
    let to_ortho =
        CoordTransform::new(&dem_srs, &ortho_srs).map_err(|e| unreadable(e.to_string()))?;

    // The orthophotos' outer extent.
    let p = ortho.geo.pixel;
    let (e0, n1) = (ortho.geo.origin_e, ortho.geo.origin_n);
    let (e1, n0) = (e0 + ortho.width as f64 * p, n1 - ortho.height as f64 * p);

    // The source's spacing in metres at the area's centre.
    let (ec, nc) = (0.5 * (e0 + e1), 0.5 * (n0 + n1));
    let (mut x, mut y) = ([ec], [nc]);
    to_dem
        .transform_coords(&mut x, &mut y, &mut [])
        .map_err(|e| unreadable(format!("the orthophotos' centre is not in its CRS: {e}")))?;
    let (c, r) = inv.apply(x[0], y[0]);
    let (mut xs, mut ys) = (Vec::new(), Vec::new());
    for (dc, dr) in [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0)] {
        let (a, b) = gt.apply(c + dc, r + dr);
        xs.push(a);
        ys.push(b);
    }
    to_ortho
        .transform_coords(&mut xs, &mut ys, &mut [])
        .map_err(|e| unreadable(e.to_string()))?;
    let dist = |i: usize| (xs[i] - xs[0]).hypot(ys[i] - ys[0]);
    let spacing = (dist(1), dist(2));
    let s = p * (spacing.0.min(spacing.1) / p).floor().max(1.0);

    // Posts from the north-west outer corner, one spacing apart.
    let (w, h) = (
        ((e1 - e0) / s).ceil() as usize + 1,
        ((n1 - n0) / s).ceil() as usize + 1,
    );
    let post = |i: usize, j: usize| ((e0 + i as f64 * s).min(e1), (n1 - j as f64 * s).max(n0));
    let (mut u, mut v) = (Vec::with_capacity(w * h), Vec::with_capacity(w * h));
    for j in 0..h {
        for i in 0..w {
            let (e, n) = post(i, j);
            u.push(e);
            v.push(n);
        }
    }
    if to_dem.transform_coords(&mut u, &mut v, &mut []).is_err() {
        // Some points fail (off the CRS's domain): transform one at a time.
        for k in 0..u.len() {
            let (i, j) = (k % w, k / w);
            let (e, n) = post(i, j);
            let (mut a, mut b) = ([e], [n]);
            if to_dem.transform_coords(&mut a, &mut b, &mut []).is_ok() {
                (u[k], v[k]) = (a[0], b[0]);
            } else {
                (u[k], v[k]) = (f64::NAN, f64::NAN);
            }
        }
    }
    // Source pixel coordinates (corner-based) of every post.
    for k in 0..u.len() {
        (u[k], v[k]) = inv.apply(u[k], v[k]);
    }
    // Covered: between the model's outermost post centres, where bilinear
    // interpolation has its four posts.
    let (umax, vmax) = (sw as f64 - 0.5, sh as f64 - 0.5);
    let covered = |k: usize| u[k] >= 0.5 && v[k] >= 0.5 && u[k] <= umax && v[k] <= vmax;
    let uncovered: Vec<usize> = (0..w * h).filter(|&k| !covered(k)).collect();
    if !uncovered.is_empty() {
        let percent = 100.0 * uncovered.len() as f64 / (w * h) as f64;
        let local = |k: usize| {
            let (e, n) = post(k % w, k / w);
            (e - local_origin[0], n - local_origin[1])
        };
        let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for &k in &uncovered {
            let (a, b) = local(k);
            (x0, y0, x1, y1) = (x0.min(a), y0.min(b), x1.max(a), y1.max(b));
        }
        let (ax0, ay0) = (e0 - local_origin[0], n0 - local_origin[1]);
        let (ax1, ay1) = (e1 - local_origin[0], n1 - local_origin[1]);
        let mut sides = Vec::new();
        let near = |a: f64, b: f64| (a - b).abs() <= s;
        if near(x0, ax0) && !(near(x1, ax1) && near(y0, ay0) && near(y1, ay1)) {
            sides.push(format!("{:.0} m in from the west edge", x1 - ax0));
        }
        if near(x1, ax1) && !near(x0, ax0) {
            sides.push(format!("{:.0} m in from the east edge", ax1 - x0));
        }
        if near(y0, ay0) && !near(y1, ay1) {
            sides.push(format!("{:.0} m in from the south edge", y1 - ay0));
        }
        if near(y1, ay1) && !near(y0, ay0) {
            sides.push(format!("{:.0} m in from the north edge", ay1 - y0));
        }
        let side = if sides.is_empty() {
            "inside the area".to_string()
        } else {
            sides.join(", ")
        };
        return Err(DemError::Uncovered {
            path: path.into(),
            percent,
            how: format!(
                "{percent:.1}% of the area has no height ({:.2} km²), {side}: local x {x0:.0} to {x1:.0} m, y {y0:.0} to {y1:.0} m (the orthophotos span x {ax0:.0} to {ax1:.0}, y {ay0:.0} to {ay1:.0})",
                percent / 100.0 * (e1 - e0) * (n1 - n0) / 1e6
            ),
        });
    }

    // The source window the posts' bilinear footprints need, with a margin so
    // that a hole's extent is seen whole.
    let margin = MAX_FILLED_HOLE as f64 + 2.0;
    let (mut c0, mut r0, mut c1, mut r1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
    for k in 0..u.len() {
        (c0, r0, c1, r1) = (c0.min(u[k]), r0.min(v[k]), c1.max(u[k]), r1.max(v[k]));
    }
    let wc0 = ((c0 - margin).floor().max(0.0)) as usize;
    let wr0 = ((r0 - margin).floor().max(0.0)) as usize;
    let wc1 = ((c1 + margin).ceil() as usize).min(sw);
    let wr1 = ((r1 + margin).ceil() as usize).min(sh);
    let (ww, wh) = (wc1 - wc0, wr1 - wr0);
    let window = band
        .read_as::<f64>((wc0 as isize, wr0 as isize), (ww, wh), (ww, wh), None)
        .map_err(|e| unreadable(e.to_string()))?;
    let (_, mut src) = window.into_shape_and_vec();
    let hole = |z: f64| !z.is_finite() || nodata.is_some_and(|nd| z == nd);
    let is_hole: Vec<bool> = src.iter().map(|&z| hole(z)).collect();

    // Source pixels the bilinear footprints of the posts touch.
    let mut needed = vec![false; ww * wh];
    for k in 0..u.len() {
        let (cu, cv) = (u[k] - 0.5 - wc0 as f64, v[k] - 0.5 - wr0 as f64);
        let (a, b) = (cu.floor(), cv.floor());
        for dc in [0.0, 1.0] {
            for dr in [0.0, 1.0] {
                let (cc, rr) = (
                    (a + dc).clamp(0.0, ww as f64 - 1.0) as usize,
                    (b + dr).clamp(0.0, wh as f64 - 1.0) as usize,
                );
                needed[rr * ww + cc] = true;
            }
        }
    }

    // Holes (8-connected no-data components) that touch needed pixels.
    let mut label = vec![usize::MAX; ww * wh];
    let mut filled = Vec::new();
    let mut stack = Vec::new();
    for start in 0..ww * wh {
        if !is_hole[start] || label[start] != usize::MAX {
            continue;
        }
        let id = start;
        let mut members = Vec::new();
        let mut touches = false;
        stack.push(start);
        label[start] = id;
        while let Some(q) = stack.pop() {
            members.push(q);
            touches |= needed[q];
            let (qc, qr) = ((q % ww) as isize, (q / ww) as isize);
            for dr in -1..=1 {
                for dc in -1..=1 {
                    let (nc, nr) = (qc + dc, qr + dr);
                    if nc < 0 || nr < 0 || nc >= ww as isize || nr >= wh as isize {
                        continue;
                    }
                    let nq = nr as usize * ww + nc as usize;
                    if is_hole[nq] && label[nq] == usize::MAX {
                        label[nq] = id;
                        stack.push(nq);
                    }
                }
            }
        }
        if !touches {
            continue;
        }
        let (mut hc0, mut hr0, mut hc1, mut hr1) = (usize::MAX, usize::MAX, 0, 0);
        for &q in &members {
            let (qc, qr) = (q % ww, q / ww);
            (hc0, hr0, hc1, hr1) = (hc0.min(qc), hr0.min(qr), hc1.max(qc), hr1.max(qr));
        }
        let (cols, rows) = (hc1 - hc0 + 1, hr1 - hr0 + 1);
        let at_edge = hc0 == 0 || hr0 == 0 || hc1 + 1 == ww || hr1 + 1 == wh;
        // Its centre, in the orthophotos' CRS.
        let (gx, gy) = gt.apply(
            wc0 as f64 + 0.5 * (hc0 + hc1 + 1) as f64,
            wr0 as f64 + 0.5 * (hr0 + hr1 + 1) as f64,
        );
        let (mut ex, mut ny) = ([gx], [gy]);
        let centre = match to_ortho.transform_coords(&mut ex, &mut ny, &mut []) {
            Ok(()) => (ex[0] - local_origin[0], ny[0] - local_origin[1]),
            Err(_) => (f64::NAN, f64::NAN),
        };
        if cols > MAX_FILLED_HOLE || rows > MAX_FILLED_HOLE || at_edge {
            let lonlat = spatial_ref("EPSG:4326")
                .ok()
                .and_then(|wgs| CoordTransform::new(&dem_srs, &wgs).ok())
                .and_then(|t| {
                    let (mut a, mut b) = ([gx], [gy]);
                    t.transform_coords(&mut a, &mut b, &mut []).ok()?;
                    Some((b[0], a[0]))
                });
            let geo = lonlat.map_or(String::new(), |(lat, lon)| {
                format!(" (lat {lat:.5}, lon {lon:.5})")
            });
            return Err(DemError::Hole {
                path: path.into(),
                where_: format!(
                    "around local x {:.0} m, y {:.0} m{geo}, source pixels {}..{} x {}..{}",
                    centre.0,
                    centre.1,
                    wc0 + hc0,
                    wc0 + hc1,
                    wr0 + hr0,
                    wr0 + hr1
                ),
                centre,
                cols,
                rows,
            });
        }
        // Linear interpolation along the row and along the column between
        // the valid posts that bound the hole, averaged.
        let values: Vec<f64> = members
            .iter()
            .map(|&q| {
                let (qc, qr) = (q % ww, q / ww);
                let along = |step: isize, horizontal: bool| {
                    let mut d = 1isize;
                    loop {
                        let (cc, rr) = if horizontal {
                            (qc as isize + step * d, qr as isize)
                        } else {
                            (qc as isize, qr as isize + step * d)
                        };
                        let k = rr as usize * ww + cc as usize;
                        if !is_hole[k] {
                            return (d as f64, src[k]);
                        }
                        d += 1;
                    }
                };
                let line = |horizontal: bool| {
                    let ((da, za), (db, zb)) = (along(-1, horizontal), along(1, horizontal));
                    za + (zb - za) * da / (da + db)
                };
                0.5 * (line(true) + line(false))
            })
            .collect();
        for (&q, z) in members.iter().zip(values) {
            src[q] = z;
        }
        filled.push(FilledHole {
            posts: members.len(),
            local: centre,
        });
    }

    // The warp: the (filled) window into a MEM dataset, GDAL's warper onto the posts.
    let warp_err = |e: gdal::errors::GdalError| DemError::Warp {
        path: path.into(),
        reason: e.to_string(),
    };
    let mem = DriverManager::get_driver_by_name("MEM").map_err(warp_err)?;
    let mut source = mem
        .create_with_band_type::<f64, _>("", ww, wh, 1)
        .map_err(warp_err)?;
    let (ox, oy) = gt.apply(wc0 as f64, wr0 as f64);
    source
        .set_geo_transform(&[ox, gt[1], gt[2], oy, gt[4], gt[5]])
        .map_err(warp_err)?;
    source.set_projection(&dem_wkt).map_err(warp_err)?;
    {
        let mut b = source.rasterband(1).map_err(warp_err)?;
        b.set_no_data_value(Some(f64::NAN)).map_err(warp_err)?;
        let mut buffer = Buffer::new((ww, wh), src);
        b.write((0, 0), (ww, wh), &mut buffer).map_err(warp_err)?;
    }
    let geo = GeoTransform {
        origin_e: e0 - 0.5 * s,
        origin_n: n1 + 0.5 * s,
        pixel: s,
    };
    let mut target = mem
        .create_with_band_type::<f32, _>("", w, h, 1)
        .map_err(warp_err)?;
    target.set_geo_transform(&geo.to_gdal()).map_err(warp_err)?;
    target.set_projection(&ortho.crs_wkt).map_err(warp_err)?;
    {
        let mut b = target.rasterband(1).map_err(warp_err)?;
        b.set_no_data_value(Some(f64::NAN)).map_err(warp_err)?;
        b.fill(f64::NAN, None).map_err(warp_err)?;
    }
    gdal::raster::reproject(&source, &target).map_err(warp_err)?;
    let out = target
        .rasterband(1)
        .and_then(|b| b.read_band_as::<f32>())
        .map_err(warp_err)?;
    let (_, mut data) = out.into_shape_and_vec();
    // Posts beyond the east and south edges: GDAL warped their own
    // location; where the model stops at the edge, they take the height of
    // the nearest post inside.
    let (last_col, last_row) = (
        ((e1 - e0) / s).floor() as usize,
        ((n1 - n0) / s).floor() as usize,
    );
    let missing = (0..w * h)
        .filter(|&k| k % w <= last_col && k / w <= last_row && !data[k].is_finite())
        .count();
    if missing > 0 {
        return Err(DemError::Warp {
            path: path.into(),
            reason: format!("{missing} posts inside the area got no height"),
        });
    }
    for j in 0..h {
        for i in 0..w {
            if !data[j * w + i].is_finite() {
                data[j * w + i] = data[j.min(last_row) * w + i.min(last_col)];
            }
        }
    }
    Ok(DemImport {
        dem: Raster {
            width: w,
            height: h,
            data,
            geo,
            crs_wkt: ortho.crs_wkt.clone(),
        },
        filled,
        source_spacing_m: spacing,
    })
}
