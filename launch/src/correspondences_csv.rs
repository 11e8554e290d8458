//! Reading the `u,v,x,y,z` correspondence CSV of `lodestar pose`.

use std::path::Path;

use anyhow::{bail, Context, Result};
use nalgebra::{Vector2, Vector3};

/// The expected header, in order.
const HEADER: [&str; 5] = ["u", "v", "x", "y", "z"];

/// Pixels and world points read from a correspondence file.
pub struct Correspondences {
    /// `(u, v)` per row, px.
    pub pixels: Vec<Vector2<f64>>,
    /// `(x, y, z)` per row, world metres.
    pub points: Vec<Vector3<f64>>,
}

/// Reads `path`. Errors name the file, the line and the field.
pub fn read(path: &Path) -> Result<Correspondences> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    parse(&text).with_context(|| format!("in {}", path.display()))
}

/// Parses the CSV text (header `u,v,x,y,z`, then one correspondence per line).
pub fn parse(text: &str) -> Result<Correspondences> {
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty());
    let Some((_, header)) = lines.next() else {
        bail!("the file is empty: expected the header u,v,x,y,z");
    };
    let names: Vec<&str> = header
        .trim_start_matches('\u{feff}')
        .split(',')
        .map(str::trim)
        .collect();
    if names != HEADER {
        bail!(
            "line 1: header is '{}', expected 'u,v,x,y,z'",
            header.trim()
        );
    }
    let mut out = Correspondences {
        pixels: Vec::new(),
        points: Vec::new(),
    };
    for (index, line) in lines {
        let number = index + 1;
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        if fields.len() != HEADER.len() {
            bail!(
                "line {number}: {} fields, expected 5 (u,v,x,y,z)",
                fields.len()
            );
        }
        let mut values = [0.0; 5];
        for (k, (field, name)) in fields.iter().zip(HEADER).enumerate() {
            let value: f64 = field.parse().map_err(|_| {
                anyhow::anyhow!("line {number}: field '{name}' is not a number: '{field}'")
            })?;
            if !value.is_finite() {
                bail!("line {number}: field '{name}' is not finite: '{field}'");
            }
            values[k] = value;
        }
        out.pixels.push(Vector2::new(values[0], values[1]));
        out.points
            .push(Vector3::new(values[2], values[3], values[4]));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_rows() {
        let c = parse("u,v,x,y,z\n1,2,3,4,5\n 6 , 7,8,9,10\n").unwrap();
        assert_eq!(c.pixels.len(), 2);
        assert_eq!(c.points[1], Vector3::new(8.0, 9.0, 10.0));
    }

    #[test]
    fn errors_name_line_and_field() {
        let e = parse("u,v,x,y,z\n1,2,3,4,5\n1,2,abc,4,5\n")
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("line 3") && e.contains("'x'"), "{e}");
        let e = parse("u,v,x,y\n").err().unwrap().to_string();
        assert!(e.contains("header"), "{e}");
        let e = parse("u,v,x,y,z\n1,2,3\n").err().unwrap().to_string();
        assert!(e.contains("line 2") && e.contains("3 fields"), "{e}");
        let e = parse("u,v,x,y,z\n1,NaN,3,4,5\n").err().unwrap().to_string();
        assert!(e.contains("'v'") && e.contains("not finite"), "{e}");
        assert!(parse("").is_err());
    }
}
