//! Middlebury `.flo` files: float32 magic 202021.25 ("PIEH"), int32 width, int32 height, then
//! width*height interleaved float32 (u, v) pairs, row-major, little-endian. Values above 1e9
//! mean "unknown".

use std::path::Path;

use super::FlowField;

/// The `.flo` magic number, as a float32.
pub const FLO_MAGIC: f32 = 202021.25;
/// Components above this are "unknown" in `.flo` ground truth.
pub const UNKNOWN_FLOW: f32 = 1e9;
/// Largest side accepted, against absurd headers.
const MAX_SIDE: i32 = 1 << 15;

/// Errors reading a `.flo` file, naming it.
#[derive(Debug, thiserror::Error)]
pub enum FloError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: {what}")]
    Invalid { path: String, what: String },
}

/// Reads a `.flo` file.
pub fn read(path: &Path) -> Result<FlowField, FloError> {
    let p = path.display().to_string();
    let b = std::fs::read(path).map_err(|source| FloError::Io {
        path: p.clone(),
        source,
    })?;
    let bad = |what: String| FloError::Invalid {
        path: p.clone(),
        what,
    };
    if b.len() < 12 {
        return Err(bad(format!(
            "{} bytes, shorter than the 12-byte header",
            b.len()
        )));
    }
    let magic = f32::from_le_bytes(b[0..4].try_into().expect("4 bytes"));
    if magic != FLO_MAGIC {
        return Err(bad(format!("magic {magic} is not {FLO_MAGIC} (PIEH)")));
    }
    let w = i32::from_le_bytes(b[4..8].try_into().expect("4 bytes"));
    let h = i32::from_le_bytes(b[8..12].try_into().expect("4 bytes"));
    if !(1..=MAX_SIDE).contains(&w) || !(1..=MAX_SIDE).contains(&h) {
        return Err(bad(format!("bad size {w}x{h}")));
    }
    let n = (w as usize) * (h as usize) * 2;
    if b.len() != 12 + 4 * n {
        return Err(bad(format!(
            "{} bytes, a {w}x{h} field needs {}",
            b.len(),
            12 + 4 * n
        )));
    }
    let uv = b[12..]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
        .collect();
    Ok(FlowField {
        width: w as usize,
        height: h as usize,
        uv,
    })
}

/// Writes a `.flo` file.
pub fn write(path: &Path, f: &FlowField) -> Result<(), FloError> {
    let mut b = Vec::with_capacity(12 + 4 * f.uv.len());
    b.extend_from_slice(&FLO_MAGIC.to_le_bytes());
    b.extend_from_slice(&(f.width as i32).to_le_bytes());
    b.extend_from_slice(&(f.height as i32).to_le_bytes());
    for v in &f.uv {
        b.extend_from_slice(&v.to_le_bytes());
    }
    std::fs::write(path, b).map_err(|source| FloError::Io {
        path: path.display().to_string(),
        source,
    })
}
