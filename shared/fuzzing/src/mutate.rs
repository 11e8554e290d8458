//! The mutator: small, stacked edits of a real seed file.
//!
//! Byte-level edits (bit flips, interesting bytes, inserts, deletes,
//! duplicated and spliced ranges, truncation) apply to every input. Text
//! inputs (CSV, TOML, YAML, JSON) also get token-level edits that reach past
//! the tokenizer: a number replaced by an extreme (`NaN`, `inf`, `1e308`,
//! `-0`, `2^64`, ...), a line duplicated, dropped, swapped or cut. Binary
//! inputs (map files, messages) get aligned word overwrites with extreme
//! integers and floats, the values a parser's arithmetic trips on.

use rand::rngs::StdRng;
use rand::Rng;

/// Numbers a parser's checks and arithmetic must survive, as text.
const EXTREME_TOKENS: &[&str] = &[
    "NaN",
    "nan",
    "inf",
    "-inf",
    "1e308",
    "-1e308",
    "1e309",
    "1e-320",
    "0",
    "-0",
    "-1",
    "0.0",
    "1",
    "2147483647",
    "2147483648",
    "-2147483649",
    "4294967295",
    "4294967296",
    "18446744073709551615",
    "18446744073709551616",
    "9223372036854775807",
    "99999999999999999999999999999",
    "1e18",
    "65536",
    "65537",
    "0x10",
    "1.5.3",
    "",
    "\"\"",
    "[]",
    "{}",
    "true",
];

/// Bytes that are separators or markers in the text formats fuzzed.
const INTERESTING_BYTES: &[u8] = &[
    0, 0xff, 0x7f, 0x80, b',', b'\n', b'\r', b'"', b'\'', b'[', b']', b'{', b'}', b':', b'=', b'#',
    b'%', b'-', b'.', b'e', b' ', b'\t', b'\\',
];

/// Words an aligned overwrite writes into a binary input.
fn extreme_word(rng: &mut StdRng, width: usize) -> Vec<u8> {
    match width {
        4 => {
            let v: u32 = match rng.random_range(0..8) {
                0 => 0,
                1 => u32::MAX,
                2 => u32::MAX / 2 + 1,
                3 => 1,
                4 => rng.random_range(0..64),
                5 => f32::NAN.to_bits(),
                6 => f32::INFINITY.to_bits(),
                _ => rng.random(),
            };
            v.to_le_bytes().to_vec()
        }
        _ => {
            let v: u64 = match rng.random_range(0..12) {
                0 => 0,
                1 => u64::MAX,
                2 => 1 << 63,
                3 => f64::NAN.to_bits(),
                4 => f64::INFINITY.to_bits(),
                5 => f64::NEG_INFINITY.to_bits(),
                6 => f64::MAX.to_bits(),
                7 => (-f64::MAX).to_bits(),
                8 => f64::MIN_POSITIVE.to_bits(),
                9 => 1e300f64.to_bits(),
                10 => rng.random_range(0..1024),
                _ => rng.random(),
            };
            v.to_le_bytes().to_vec()
        }
    }
}

/// What kind of input a seed is, which decides the edits applied.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum InputKind {
    /// Line-oriented text (CSV, TOML, YAML, JSON).
    Text,
    /// A binary layout (map file, GeoTIFF, message).
    Binary,
}

/// Mutates seed inputs with a seeded generator (the same seed, the same cases).
pub struct Mutator {
    rng: StdRng,
}

impl Mutator {
    /// A mutator drawing from `rng`.
    pub fn new(rng: StdRng) -> Self {
        Self { rng }
    }

    /// The generator, for targets that draw more (which seed, random bytes).
    pub fn rng(&mut self) -> &mut StdRng {
        &mut self.rng
    }

    /// `seed` with one to six stacked edits; `others` are the target's other
    /// seeds, spliced from. One case in sixteen is random bytes instead of
    /// edits, and one in sixteen the seed itself unchanged (it must still
    /// parse: a seed that fails shows a target that refuses everything).
    pub fn mutate(&mut self, seed: &[u8], others: &[&[u8]], kind: InputKind) -> Vec<u8> {
        match self.rng.random_range(0..16) {
            0 => {
                let len = self.rng.random_range(0..=seed.len().clamp(16, 4096));
                return (0..len).map(|_| self.rng.random()).collect();
            }
            1 => return seed.to_vec(),
            _ => {}
        }
        let mut out = seed.to_vec();
        let edits = 1 + self
            .rng
            .random_range(0..6usize)
            .min(self.rng.random_range(0..6));
        for _ in 0..edits {
            match kind {
                InputKind::Text if self.rng.random_bool(0.6) => self.text_edit(&mut out),
                InputKind::Binary if self.rng.random_bool(0.5) => self.word_edit(&mut out),
                _ => self.byte_edit(&mut out, others, kind),
            }
        }
        out
    }

    fn index(&mut self, len: usize) -> usize {
        if len == 0 {
            0
        } else {
            self.rng.random_range(0..len)
        }
    }

    /// A range of at most `max` bytes inside `len`.
    fn range(&mut self, len: usize, max: usize) -> (usize, usize) {
        let start = self.index(len);
        let n = self.rng.random_range(0..=max.min(len - start.min(len)));
        (start, start + n)
    }

    /// A random byte: mostly ASCII in text, so that most edits keep the
    /// file readable as UTF-8 and reach the parser (raw bytes still come
    /// from bit flips of the high bit and the all-random cases).
    fn byte(&mut self, kind: InputKind) -> u8 {
        match kind {
            InputKind::Text if self.rng.random_bool(0.95) => self.rng.random_range(0..128),
            _ => self.rng.random(),
        }
    }

    fn byte_edit(&mut self, out: &mut Vec<u8>, others: &[&[u8]], kind: InputKind) {
        let len = out.len();
        match self.rng.random_range(0..9) {
            0 | 1 if len > 0 => {
                let i = self.index(len);
                let top = if kind == InputKind::Text && self.rng.random_bool(0.95) {
                    7
                } else {
                    8
                };
                out[i] ^= 1 << self.rng.random_range(0..top);
            }
            2 if len > 0 => {
                let i = self.index(len);
                out[i] = INTERESTING_BYTES[self.index(INTERESTING_BYTES.len())];
            }
            3 => {
                let i = self.index(len + 1);
                let n = self.rng.random_range(1..=16);
                let bytes: Vec<u8> = (0..n).map(|_| self.byte(kind)).collect();
                out.splice(i..i, bytes);
            }
            4 if len > 0 => {
                let (a, b) = self.range(len, 64);
                out.drain(a..b);
            }
            5 if len > 0 => {
                let (a, b) = self.range(len, 256);
                let copy = out[a..b].to_vec();
                let at = self.index(len + 1);
                out.splice(at..at, copy);
            }
            6 if !others.is_empty() => {
                // Splice: a range of another seed over a range of this one.
                let other = others[self.index(others.len())];
                if !other.is_empty() {
                    let (a, b) = self.range(other.len(), 512);
                    let (c, d) = self.range(len, 512);
                    out.splice(c..d, other[a..b].iter().copied());
                }
            }
            7 if len > 0 => {
                let at = self.index(len);
                out.truncate(at);
            }
            _ if len > 0 => {
                let i = self.index(len);
                out[i] = self.byte(kind);
            }
            _ => {
                let b = self.byte(kind);
                out.push(b);
            }
        }
    }

    fn word_edit(&mut self, out: &mut [u8]) {
        let width = if self.rng.random_bool(0.5) { 4 } else { 8 };
        if out.len() < width {
            return;
        }
        let slots = out.len() / width;
        let at = self.index(slots) * width;
        let word = extreme_word(&mut self.rng, width);
        out[at..at + width].copy_from_slice(&word);
    }

    fn text_edit(&mut self, out: &mut Vec<u8>) {
        match self.rng.random_range(0..6) {
            0..=2 => self.replace_number(out),
            3 => self.line_edit(out),
            4 => {
                // A number or extreme token inserted at a random place.
                let at = self.index(out.len() + 1);
                let token = EXTREME_TOKENS[self.index(EXTREME_TOKENS.len())];
                out.splice(at..at, token.bytes());
            }
            _ => {
                // A run of one byte: long lines, deep nesting.
                let at = self.index(out.len() + 1);
                let byte = INTERESTING_BYTES[self.index(INTERESTING_BYTES.len())];
                let n = self.rng.random_range(1..=512);
                out.splice(at..at, std::iter::repeat_n(byte, n));
            }
        }
    }

    /// Replaces one numeric token (`-12.5e3`) by an extreme or a perturbed value.
    fn replace_number(&mut self, out: &mut Vec<u8>) {
        let tokens = numeric_tokens(out);
        if tokens.is_empty() {
            return self.line_edit(out);
        }
        let (a, b) = tokens[self.index(tokens.len())];
        let replacement = match self.rng.random_range(0..4) {
            0 => {
                // The same number scaled or negated: plausible, still wrong.
                let v: f64 = std::str::from_utf8(&out[a..b])
                    .ok()
                    .and_then(|s| s.parse().ok())
                    .unwrap_or(1.0);
                let f = [-1.0, 0.0, 1e-9, 1e3, 1e9, 1.0000001][self.index(6)];
                format!("{}", v * f)
            }
            _ => EXTREME_TOKENS[self.index(EXTREME_TOKENS.len())].to_string(),
        };
        out.splice(a..b, replacement.into_bytes());
    }

    fn line_edit(&mut self, out: &mut Vec<u8>) {
        let lines = line_spans(out);
        if lines.is_empty() {
            return;
        }
        let (a, b) = lines[self.index(lines.len())];
        match self.rng.random_range(0..5) {
            0 => {
                // Duplicated, up to a few hundred times.
                let n = if self.rng.random_bool(0.8) {
                    1
                } else {
                    self.rng.random_range(2..=300)
                };
                let line = out[a..b].to_vec();
                let mut copies = Vec::with_capacity(line.len() * n);
                for _ in 0..n {
                    copies.extend_from_slice(&line);
                }
                out.splice(b..b, copies);
            }
            1 => {
                out.drain(a..b);
            }
            2 => {
                // Cut inside the line.
                let cut = a + self.index(b - a);
                out.drain(cut..b.saturating_sub(1).max(cut));
            }
            3 => {
                // Swapped with another line.
                let (c, d) = lines[self.index(lines.len())];
                if (c, d) != (a, b) {
                    let (first, second) = if a < c {
                        ((a, b), (c, d))
                    } else {
                        ((c, d), (a, b))
                    };
                    let one = out[first.0..first.1].to_vec();
                    let two = out[second.0..second.1].to_vec();
                    out.splice(second.0..second.1, one);
                    out.splice(first.0..first.1, two);
                }
            }
            _ => out.truncate(b),
        }
    }
}

/// Byte ranges of the numeric tokens of `text` (digits with sign, point and exponent).
pub fn numeric_tokens(text: &[u8]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < text.len() {
        let c = text[i];
        let starts = c.is_ascii_digit()
            || ((c == b'-' || c == b'+' || c == b'.')
                && text.get(i + 1).is_some_and(|d| d.is_ascii_digit()));
        if starts && (i == 0 || !text[i - 1].is_ascii_alphanumeric()) {
            let start = i;
            i += 1;
            while i < text.len() {
                let d = text[i];
                let exponent_sign = (d == b'-' || d == b'+') && matches!(text[i - 1], b'e' | b'E');
                if d.is_ascii_digit() || d == b'.' || d == b'e' || d == b'E' || exponent_sign {
                    i += 1;
                } else {
                    break;
                }
            }
            out.push((start, i));
        } else {
            i += 1;
        }
    }
    out
}

/// Byte ranges of the lines of `text`, each with its newline.
fn line_spans(text: &[u8]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut start = 0;
    for (i, &c) in text.iter().enumerate() {
        if c == b'\n' {
            out.push((start, i + 1));
            start = i + 1;
        }
    }
    if start < text.len() {
        out.push((start, text.len()));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn numeric_tokens_finds_numbers_not_names() {
        let text = b"t,ax,ay\n0.1,-2.5e-3,7\nk1: 3";
        let found: Vec<&str> = numeric_tokens(text)
            .iter()
            .map(|&(a, b)| std::str::from_utf8(&text[a..b]).unwrap())
            .collect();
        assert_eq!(found, ["0.1", "-2.5e-3", "7", "3"]);
    }

    #[test]
    fn the_same_seed_gives_the_same_cases_and_cases_differ() {
        let seed = b"t,ax,ay,az\n0.0,1.0,2.0,3.0\n0.1,1.0,2.0,3.0\n".as_slice();
        let run = |s| {
            let mut m = Mutator::new(StdRng::seed_from_u64(s));
            (0..200)
                .map(|_| m.mutate(seed, &[], InputKind::Text))
                .collect::<Vec<_>>()
        };
        let a = run(7);
        assert_eq!(a, run(7));
        let distinct: std::collections::HashSet<_> = a.iter().collect();
        assert!(distinct.len() > 150, "{} distinct of 200", distinct.len());
        // Some cases must carry an extreme number where a number was.
        assert!(a
            .iter()
            .any(|c| c.windows(3).any(|w| w == b"NaN" || w == b"inf")));
    }
}
