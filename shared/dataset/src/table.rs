//! The dataset's CSV tables: a header from a known set, numbers in every
//! other field, times strictly increasing, and for the time series the
//! flight reads every tick (motion, truth) no hole longer than a tick.

use std::path::{Path, PathBuf};

use crate::error::{io, DatasetError};

/// A parsed CSV table: which accepted header it had and its rows.
#[derive(Clone, Debug)]
pub(crate) struct Table {
    /// The file.
    pub path: PathBuf,
    /// Index of the header among the accepted ones.
    pub form: usize,
    /// Rows: 1-based line and the fields (all but text columns parsed as numbers).
    pub rows: Vec<Row>,
}

/// One CSV row.
#[derive(Clone, Debug)]
pub(crate) struct Row {
    /// 1-based line in the file.
    pub line: usize,
    /// Numeric fields, NaN where a column is text.
    pub numbers: Vec<f64>,
    /// The raw fields.
    pub text: Vec<String>,
}

/// Reads `path`; `headers` are the accepted headers; `text_columns` the
/// names of columns that are not numbers. Blank lines are skipped.
pub(crate) fn read(
    path: &Path,
    headers: &[&str],
    text_columns: &[&str],
) -> Result<Table, DatasetError> {
    let content = std::fs::read_to_string(path).map_err(io(path))?;
    let mut lines = content.lines().enumerate();
    let header = lines
        .by_ref()
        .find(|(_, l)| !l.trim().is_empty())
        .map(|(_, l)| l.trim().to_string())
        .unwrap_or_default();
    let normalized: String = header
        .split(',')
        .map(str::trim)
        .collect::<Vec<_>>()
        .join(",");
    let form = headers
        .iter()
        .position(|h| *h == normalized)
        .ok_or_else(|| DatasetError::Header {
            path: path.into(),
            found: header.clone(),
            expected: headers
                .iter()
                .map(|h| format!("`{h}`"))
                .collect::<Vec<_>>()
                .join(" or "),
        })?;
    let columns: Vec<String> = normalized.split(',').map(String::from).collect();
    let mut rows = Vec::new();
    for (i, l) in lines {
        if l.trim().is_empty() {
            continue;
        }
        let line = i + 1;
        let text: Vec<String> = l.split(',').map(|f| f.trim().to_string()).collect();
        if text.len() != columns.len() {
            return Err(DatasetError::Field {
                path: path.into(),
                line,
                column: columns.last().cloned().unwrap_or_default(),
                reason: format!("{} fields, expected {}", text.len(), columns.len()),
            });
        }
        let mut numbers = Vec::with_capacity(text.len());
        for (c, f) in columns.iter().zip(&text) {
            if text_columns.contains(&c.as_str()) {
                numbers.push(f64::NAN);
                continue;
            }
            let v: f64 = f.parse().map_err(|_| DatasetError::Field {
                path: path.into(),
                line,
                column: c.clone(),
                reason: format!("`{f}` is not a number"),
            })?;
            if !v.is_finite() {
                return Err(DatasetError::NotFinite {
                    path: path.into(),
                    line,
                    column: c.clone(),
                    value: f.clone(),
                });
            }
            numbers.push(v);
        }
        rows.push(Row {
            line,
            numbers,
            text,
        });
    }
    if rows.is_empty() {
        return Err(DatasetError::Empty { path: path.into() });
    }
    let table = Table {
        path: path.into(),
        form,
        rows,
    };
    table.check_increasing()?;
    Ok(table)
}

impl Table {
    /// Times (column 0) strictly increase.
    fn check_increasing(&self) -> Result<(), DatasetError> {
        for w in self.rows.windows(2) {
            if w[1].numbers[0] <= w[0].numbers[0] {
                return Err(DatasetError::NotMonotonic {
                    path: self.path.clone(),
                    line: w[1].line,
                    t: w[1].numbers[0],
                    previous: w[0].numbers[0],
                });
            }
        }
        Ok(())
    }

    /// No hole longer than `tick` between rows, nor between the flight's
    /// start (t = 0) and the first row.
    pub fn check_holes(&self, tick: f64) -> Result<(), DatasetError> {
        // A microsecond of slack: times written as decimal seconds.
        let limit = tick + 1e-6;
        let mut previous = 0.0_f64;
        for r in &self.rows {
            let t = r.numbers[0];
            if t - previous > limit {
                return Err(DatasetError::Gap {
                    path: self.path.clone(),
                    from: previous,
                    to: t,
                    tick,
                });
            }
            previous = previous.max(t);
        }
        Ok(())
    }
}
