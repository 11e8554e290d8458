//! North-up rasters with their geo-reference, and bilinear sampling in the
//! local world frame.

/// GDAL's affine geo-transform restricted to north-up grids: pixel `(col, row)`
/// has its top-left corner at `(origin_e + col * pixel, origin_n - row * pixel)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GeoTransform {
    /// Easting of the raster's top-left corner, CRS units (m).
    pub origin_e: f64,
    /// Northing of the raster's top-left corner, CRS units (m).
    pub origin_n: f64,
    /// Pixel size, m (square pixels).
    pub pixel: f64,
}

impl GeoTransform {
    /// From GDAL's six numbers; `None` unless north-up with square pixels.
    pub fn from_gdal(gt: [f64; 6]) -> Option<Self> {
        let square = gt[1] > 0.0 && (gt[5] + gt[1]).abs() <= 1e-9 * gt[1];
        (square && gt[2] == 0.0 && gt[4] == 0.0).then_some(Self {
            origin_e: gt[0],
            origin_n: gt[3],
            pixel: gt[1],
        })
    }

    /// GDAL's six numbers.
    pub fn to_gdal(&self) -> [f64; 6] {
        [
            self.origin_e,
            self.pixel,
            0.0,
            self.origin_n,
            0.0,
            -self.pixel,
        ]
    }
}

/// A single-band raster, row-major from the north-west corner.
#[derive(Clone, Debug, PartialEq)]
pub struct Raster<T> {
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// `width * height` values.
    pub data: Vec<T>,
    /// Where it lies.
    pub geo: GeoTransform,
    /// The CRS as WKT.
    pub crs_wkt: String,
}

impl<T: Copy + Into<f64>> Raster<T> {
    /// Continuous pixel coordinates of a CRS point; pixel centres are at `i + 0.5`.
    #[inline]
    pub fn to_pixel(&self, e: f64, n: f64) -> (f64, f64) {
        (
            (e - self.geo.origin_e) / self.geo.pixel,
            (self.geo.origin_n - n) / self.geo.pixel,
        )
    }

    /// CRS coordinates of a continuous pixel position.
    #[inline]
    pub fn to_crs(&self, col: f64, row: f64) -> (f64, f64) {
        (
            self.geo.origin_e + col * self.geo.pixel,
            self.geo.origin_n - row * self.geo.pixel,
        )
    }

    /// Value of pixel `(col, row)`.
    #[inline]
    pub fn at(&self, col: usize, row: usize) -> T {
        self.data[row * self.width + col]
    }

    /// Bilinear interpolation between pixel centres at a CRS point; `None`
    /// outside the area the centres span.
    #[inline]
    pub fn sample(&self, e: f64, n: f64) -> Option<f64> {
        let (c, r) = self.to_pixel(e, n);
        self.sample_centres(c - 0.5, r - 0.5)
    }

    /// Bilinear interpolation at `(u, v)` in centre coordinates (pixel
    /// `(col, row)`'s centre is at `(col, row)`); `None` outside.
    #[inline]
    pub fn sample_centres(&self, u: f64, v: f64) -> Option<f64> {
        bilinear_centres(&self.data, self.width, self.height, u, v)
    }

    /// The CRS extent covered by pixel centres: `(e_min, n_min, e_max, n_max)`.
    pub fn centre_extent(&self) -> (f64, f64, f64, f64) {
        let (e0, n1) = self.to_crs(0.5, 0.5);
        let (e1, n0) = self.to_crs(self.width as f64 - 0.5, self.height as f64 - 0.5);
        (e0, n0, e1, n1)
    }
}

/// Bilinear interpolation in a row-major `width` x `height` grid at `(u, v)`
/// in centre coordinates (value `(col, row)` at `(col, row)`); `None`
/// outside the span of the centres. A raster's [`Raster::sample_centres`],
/// for grids held elsewhere (a frame in shared memory).
#[inline]
pub fn bilinear_centres<T: Copy + Into<f64>>(
    data: &[T],
    width: usize,
    height: usize,
    u: f64,
    v: f64,
) -> Option<f64> {
    if !(u >= 0.0 && v >= 0.0) {
        return None;
    }
    let (c, r) = (u as usize, v as usize);
    if c + 1 >= width || r + 1 >= height {
        return None;
    }
    let (fx, fy) = (u - c as f64, v - r as f64);
    let i = r * width + c;
    let (a, b) = (data[i].into(), data[i + 1].into());
    let (d, e) = (data[i + width].into(), data[i + width + 1].into());
    let top = a + (b - a) * fx;
    let bottom = d + (e - d) * fx;
    Some(top + (bottom - top) * fy)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bilinear_reproduces_a_plane() {
        let geo = GeoTransform {
            origin_e: 1000.0,
            origin_n: 2000.0,
            pixel: 2.0,
        };
        let (w, h) = (8, 6);
        let plane = |e: f64, n: f64| 0.5 * e - 0.25 * n + 3.0;
        let mut data = vec![0f32; w * h];
        for r in 0..h {
            for c in 0..w {
                let (e, n) = (
                    1000.0 + (c as f64 + 0.5) * 2.0,
                    2000.0 - (r as f64 + 0.5) * 2.0,
                );
                data[r * w + c] = plane(e, n) as f32;
            }
        }
        let raster = Raster {
            width: w,
            height: h,
            data,
            geo,
            crs_wkt: String::new(),
        };
        let v = raster.sample(1005.3, 1993.1).unwrap();
        assert!((v - plane(1005.3, 1993.1)).abs() < 1e-3);
        assert!(raster.sample(999.0, 1995.0).is_none());
        assert!(raster.sample(1015.5, 1995.0).is_none());
    }

    #[test]
    fn geo_transform_round_trip_and_rejects_rotation() {
        let g = GeoTransform {
            origin_e: 335440.0,
            origin_n: 5862000.0,
            pixel: 10.0,
        };
        assert_eq!(GeoTransform::from_gdal(g.to_gdal()), Some(g));
        assert!(GeoTransform::from_gdal([0.0, 10.0, 0.1, 0.0, 0.0, -10.0]).is_none());
        assert!(GeoTransform::from_gdal([0.0, 10.0, 0.0, 0.0, 0.0, -5.0]).is_none());
    }
}
