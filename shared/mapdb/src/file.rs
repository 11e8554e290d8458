//! The map file: versioned, checksummed (see the crate doc for the layout).

use std::path::{Path, PathBuf};

use lodestar_features::DetectorKind;
use nalgebra::Vector3;

use crate::database::{Landmark, MapDatabase, MapGeoref};

const MAGIC: &[u8; 8] = b"LDSTRMAP";
/// The version written; version 1 (without the georef block) is still read.
const VERSION: u32 = 2;
/// Longest CRS text accepted in a map file (a WKT is a few kB).
const MAX_CRS: usize = 1 << 16;

/// Why a map file could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum MapFileError {
    /// The file could not be opened, read or written.
    #[error("map file {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// Not a lodestar map.
    #[error("{path} is not a lodestar map file (bad magic)")]
    BadMagic {
        /// The file.
        path: PathBuf,
    },
    /// Written by another format version.
    #[error(
        "map file {path} has format version {found}, this lodestar reads versions 1 to {VERSION}"
    )]
    Version {
        /// The file.
        path: PathBuf,
        /// The version found.
        found: u32,
    },
    /// Shorter than its header says.
    #[error("map file {path} is truncated: {len} bytes, its header needs {needed}")]
    Truncated {
        /// The file.
        path: PathBuf,
        /// Its length.
        len: usize,
        /// The length its header implies.
        needed: usize,
    },
    /// The contents do not match the stored checksum.
    #[error("map file {path} is corrupt: CRC-32 {computed:08x} but the file says {stored:08x}")]
    Checksum {
        /// The file.
        path: PathBuf,
        /// Stored CRC.
        stored: u32,
        /// Computed CRC.
        computed: u32,
    },
    /// A field holds an impossible value.
    #[error("map file {path}: {reason}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// Built from another world.
    #[error("map file {path} was built from another world (fingerprint {map:016x}, this world {world:016x})")]
    WorldMismatch {
        /// The file.
        path: PathBuf,
        /// The map's fingerprint.
        map: u64,
        /// The world's.
        world: u64,
    },
}

struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl Reader<'_> {
    fn take<const N: usize>(&mut self) -> [u8; N] {
        let out: [u8; N] = self.bytes[self.at..self.at + N]
            .try_into()
            .expect("length checked");
        self.at += N;
        out
    }
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.take())
    }
    fn u64(&mut self) -> u64 {
        u64::from_le_bytes(self.take())
    }
    fn f64(&mut self) -> f64 {
        f64::from_le_bytes(self.take())
    }
}

const HEADER: usize = 8 + 4 + 1 + 2 + 1 + 8 + 8 + 8 + 8 + 8 + 4 + 4;
const LANDMARK: usize = 3 * 8 + 4;
/// The georef block of version 2 without its CRS text.
const GEOREF: usize = 5 * 8 + 4;

impl MapDatabase {
    /// Writes the map to `path`.
    pub fn save(&self, path: &Path) -> Result<(), MapFileError> {
        let bytes = self.detector.family().bytes();
        let mut out = Vec::with_capacity(
            HEADER + self.landmarks.len() * (LANDMARK + bytes) + 4 * self.cell_starts.len() + 4,
        );
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&VERSION.to_le_bytes());
        out.push(self.detector.code());
        out.extend_from_slice(&(bytes as u16).to_le_bytes());
        out.push(0);
        out.extend_from_slice(&self.world_fingerprint.to_le_bytes());
        out.extend_from_slice(&(self.landmarks.len() as u64).to_le_bytes());
        out.extend_from_slice(&self.cell_size.to_le_bytes());
        out.extend_from_slice(&self.grid_origin.0.to_le_bytes());
        out.extend_from_slice(&self.grid_origin.1.to_le_bytes());
        out.extend_from_slice(&self.grid_size.0.to_le_bytes());
        out.extend_from_slice(&self.grid_size.1.to_le_bytes());
        let empty = MapGeoref {
            crs: String::new(),
            local_origin: [0.0; 2],
            template_gsd: 0.0,
            heights: (0.0, 0.0),
        };
        let g = self.georef.as_ref().unwrap_or(&empty);
        for v in [
            g.local_origin[0],
            g.local_origin[1],
            g.template_gsd,
            g.heights.0,
            g.heights.1,
        ] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&(g.crs.len() as u32).to_le_bytes());
        out.extend_from_slice(g.crs.as_bytes());
        for s in &self.cell_starts {
            out.extend_from_slice(&s.to_le_bytes());
        }
        for l in &self.landmarks {
            for v in l.position.iter() {
                out.extend_from_slice(&v.to_le_bytes());
            }
            out.extend_from_slice(&l.response.to_le_bytes());
        }
        out.extend_from_slice(&self.descriptors);
        let crc = crc32fast::hash(&out);
        out.extend_from_slice(&crc.to_le_bytes());
        std::fs::write(path, out).map_err(|source| MapFileError::Io {
            path: path.into(),
            source,
        })
    }

    /// Reads a map from `path`; with `world_fingerprint`, refuses a map of another world.
    pub fn load(path: &Path, world_fingerprint: Option<u64>) -> Result<Self, MapFileError> {
        let p = || path.to_path_buf();
        let bytes = std::fs::read(path).map_err(|source| MapFileError::Io { path: p(), source })?;
        if bytes.len() < HEADER + 4 || &bytes[..8] != MAGIC {
            if bytes.len() >= 8 && &bytes[..8] == MAGIC {
                return Err(MapFileError::Truncated {
                    path: p(),
                    len: bytes.len(),
                    needed: HEADER + 4,
                });
            }
            return Err(MapFileError::BadMagic { path: p() });
        }
        let mut r = Reader {
            bytes: &bytes,
            at: 8,
        };
        let version = r.u32();
        if !(1..=VERSION).contains(&version) {
            return Err(MapFileError::Version {
                path: p(),
                found: version,
            });
        }
        let [code] = r.take::<1>();
        let descriptor_bytes = u16::from_le_bytes(r.take()) as usize;
        let _reserved = r.take::<1>();
        let fingerprint = r.u64();
        let count = r.u64() as usize;
        let cell_size = r.f64();
        let origin = (r.f64(), r.f64());
        let (nx, ny) = (r.u32(), r.u32());
        let invalid = |reason: String| MapFileError::Invalid { path: p(), reason };
        let detector = DetectorKind::from_code(code)
            .ok_or_else(|| invalid(format!("unknown detector code {code}")))?;
        if descriptor_bytes != detector.family().bytes() {
            return Err(invalid(format!(
                "descriptor size {descriptor_bytes} does not fit detector {}",
                detector.name()
            )));
        }
        let cells = (nx as usize)
            .checked_mul(ny as usize)
            .filter(|&c| c > 0 && c < 1 << 28);
        let cells = cells.ok_or_else(|| invalid(format!("index grid {nx} x {ny}")))?;
        // Version 2: the georef block's numbers and the length of its CRS text.
        let (georef_numbers, crs_len) = if version >= 2 {
            if bytes.len() < HEADER + GEOREF + 4 {
                return Err(MapFileError::Truncated {
                    path: p(),
                    len: bytes.len(),
                    needed: HEADER + GEOREF + 4,
                });
            }
            let numbers = [r.f64(), r.f64(), r.f64(), r.f64(), r.f64()];
            let len = r.u32() as usize;
            if len > MAX_CRS {
                return Err(invalid(format!(
                    "CRS text of {len} bytes (at most {MAX_CRS})"
                )));
            }
            (Some(numbers), len)
        } else {
            (None, 0)
        };
        let georef_bytes = if version >= 2 { GEOREF + crs_len } else { 0 };
        let needed = count
            .checked_mul(LANDMARK + descriptor_bytes)
            .and_then(|v| v.checked_add(HEADER + georef_bytes + 4 * (cells + 1) + 4));
        let needed = needed.ok_or_else(|| invalid(format!("{count} landmarks")))?;
        if bytes.len() < needed {
            return Err(MapFileError::Truncated {
                path: p(),
                len: bytes.len(),
                needed,
            });
        }
        if bytes.len() > needed {
            return Err(invalid(format!(
                "{} bytes after the checksum",
                bytes.len() - needed
            )));
        }
        let stored = u32::from_le_bytes(bytes[needed - 4..].try_into().expect("4 bytes"));
        let computed = crc32fast::hash(&bytes[..needed - 4]);
        if stored != computed {
            return Err(MapFileError::Checksum {
                path: p(),
                stored,
                computed,
            });
        }
        if let Some(world) = world_fingerprint {
            if world != fingerprint {
                return Err(MapFileError::WorldMismatch {
                    path: p(),
                    map: fingerprint,
                    world,
                });
            }
        }
        let georef = match georef_numbers {
            Some([e, n, gsd, lo, hi]) => {
                let crs = std::str::from_utf8(&bytes[r.at..r.at + crs_len])
                    .map_err(|_| invalid("the CRS is not UTF-8 text".into()))?
                    .to_string();
                r.at += crs_len;
                if crs.is_empty() {
                    None // written from a map without a georef
                } else if ![e, n, gsd, lo, hi].iter().all(|v| v.is_finite())
                    || gsd <= 0.0
                    || lo > hi
                {
                    return Err(invalid(format!(
                        "georef: origin ({e}, {n}), template pixel {gsd} m, heights {lo} to {hi} m"
                    )));
                } else {
                    Some(MapGeoref {
                        crs,
                        local_origin: [e, n],
                        template_gsd: gsd,
                        heights: (lo, hi),
                    })
                }
            }
            None => None,
        };
        let cell_starts: Vec<u32> = (0..=cells).map(|_| r.u32()).collect();
        if cell_starts.last().copied() != Some(count as u32)
            || cell_starts.windows(2).any(|w| w[0] > w[1])
        {
            return Err(invalid("the index does not cover the landmarks".into()));
        }
        let landmarks = (0..count)
            .map(|_| {
                let position = Vector3::new(r.f64(), r.f64(), r.f64());
                let response = f32::from_le_bytes(r.take());
                Landmark { position, response }
            })
            .collect();
        let descriptors = bytes[r.at..r.at + count * descriptor_bytes].to_vec();
        Ok(Self {
            detector,
            world_fingerprint: fingerprint,
            landmarks,
            descriptors,
            cell_size,
            grid_origin: origin,
            grid_size: (nx, ny),
            cell_starts,
            georef,
        })
    }
}
