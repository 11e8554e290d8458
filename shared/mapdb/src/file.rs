//! The map file: versioned, checksummed (see the crate doc for the layout).

use std::path::{Path, PathBuf};

use lodestar_features::DetectorKind;
use nalgebra::Vector3;

use crate::database::{Landmark, MapDatabase};

const MAGIC: &[u8; 8] = b"LDSTRMAP";
const VERSION: u32 = 1;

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
    #[error("map file {path} has format version {found}, this lodestar reads version {VERSION}")]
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
        if version != VERSION {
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
        let needed = count
            .checked_mul(LANDMARK + descriptor_bytes)
            .and_then(|v| v.checked_add(HEADER + 4 * (cells + 1) + 4));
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
        })
    }
}
