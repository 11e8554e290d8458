//! Deterministic procedural noise: hashed lattice values, smooth value
//! noise, fractal sums of it (fBm) and jittered Voronoi cells. Everything is a
//! pure function of the coordinates and a seed, so a world regenerates
//! bit for bit.

/// A 64-bit hash of a lattice point and a seed (SplitMix64 finaliser).
#[inline]
pub fn hash(ix: i64, iy: i64, seed: u64) -> u64 {
    let mut z = (ix as u64)
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add((iy as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F))
        .wrapping_add(seed.wrapping_mul(0x1656_67B1_9E37_79F9));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// `hash` mapped to `[0, 1)`.
#[inline]
pub fn hash01(ix: i64, iy: i64, seed: u64) -> f64 {
    (hash(ix, iy, seed) >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// Value noise in `[-1, 1]` with a C² quintic fade between lattice points.
#[inline]
pub fn value_noise(x: f64, y: f64, seed: u64) -> f64 {
    let (fx, fy) = (x.floor(), y.floor());
    let (ix, iy) = (fx as i64, fy as i64);
    let (tx, ty) = (x - fx, y - fy);
    let fade = |t: f64| t * t * t * (t * (t * 6.0 - 15.0) + 10.0);
    let (u, v) = (fade(tx), fade(ty));
    let a = hash01(ix, iy, seed);
    let b = hash01(ix + 1, iy, seed);
    let c = hash01(ix, iy + 1, seed);
    let d = hash01(ix + 1, iy + 1, seed);
    let top = a + (b - a) * u;
    let bottom = c + (d - c) * u;
    2.0 * (top + (bottom - top) * v) - 1.0
}

/// Fractal Brownian motion: `octaves` of value noise, each twice the
/// frequency and half the amplitude of the last, normalised to about `[-1, 1]`.
#[inline]
pub fn fbm(x: f64, y: f64, seed: u64, octaves: u32) -> f64 {
    let (mut sum, mut amp, mut norm, mut f) = (0.0, 1.0, 0.0, 1.0);
    for o in 0..octaves {
        // Rotate each octave a little so lattice axes do not line up.
        let (s, c) = (0.5 * o as f64).sin_cos();
        let (rx, ry) = (c * x - s * y, s * x + c * y);
        sum += amp * value_noise(rx * f, ry * f, seed.wrapping_add(o as u64 * 1013));
        norm += amp;
        amp *= 0.5;
        f *= 2.0;
    }
    sum / norm
}

/// The nearest jittered Voronoi site of a point.
#[derive(Clone, Copy, Debug)]
pub struct VoronoiHit {
    /// The cell's identity (a hash of its lattice position).
    pub id: u64,
    /// Distance to the nearest site.
    pub d1: f64,
    /// Distance to the second nearest site.
    pub d2: f64,
    /// The nearest site.
    pub site: (f64, f64),
}

/// Jittered-grid Voronoi cells of size `cell`: the site of lattice cell
/// `(i, j)` is at a hashed position inside it.
pub fn voronoi(x: f64, y: f64, cell: f64, seed: u64) -> VoronoiHit {
    let (gx, gy) = ((x / cell).floor() as i64, (y / cell).floor() as i64);
    let mut best = VoronoiHit {
        id: 0,
        d1: f64::INFINITY,
        d2: f64::INFINITY,
        site: (0.0, 0.0),
    };
    for j in gy - 1..=gy + 1 {
        for i in gx - 1..=gx + 1 {
            let h = hash(i, j, seed);
            let sx = (i as f64 + 0.1 + 0.8 * ((h & 0xffff) as f64 / 65535.0)) * cell;
            let sy = (j as f64 + 0.1 + 0.8 * (((h >> 16) & 0xffff) as f64 / 65535.0)) * cell;
            let d = ((x - sx).powi(2) + (y - sy).powi(2)).sqrt();
            if d < best.d1 {
                best.d2 = best.d1;
                best.d1 = d;
                best.id = h;
                best.site = (sx, sy);
            } else if d < best.d2 {
                best.d2 = d;
            }
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_is_deterministic_bounded_and_continuous() {
        let a = fbm(123.4, -56.7, 9, 5);
        assert_eq!(a, fbm(123.4, -56.7, 9, 5));
        assert!((-1.0..=1.0).contains(&a));
        let b = fbm(123.4 + 1e-6, -56.7, 9, 5);
        assert!((a - b).abs() < 1e-4);
        assert_ne!(fbm(123.4, -56.7, 10, 5), a);
    }

    #[test]
    fn voronoi_distances_are_ordered() {
        let v = voronoi(517.0, 203.0, 100.0, 3);
        assert!(v.d1 <= v.d2);
        let same = voronoi(v.site.0, v.site.1, 100.0, 3);
        assert_eq!(same.id, v.id);
        assert!(same.d1 < 1e-9);
    }
}
