//! What every stage's settings type shares: the error a `validate` returns (the key at fault, as
//! written in the pipeline file, and what is wrong with it) and the range checks behind it.
//!
//! Each stage owns one settings type (`LocateSettings`, `LinkParams`, `ProfileParams`, `StatsParams`,
//! `FitParams`, `DemoParams`, `PreprocessSettings`): serde with unknown keys refused, `Default` as the
//! only place its defaults live, one `validate` as the only check. The pipeline file embeds them as
//! its tables (and prefixes the table to the key); the command line fills them from its flags (and
//! names the flag `--key-with-dashes`).

/// A setting outside its allowed range.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{key}: {problem}")]
pub struct Invalid {
    /// The key inside its table (`max_chi2`, `diameters[1]`).
    pub key: String,
    pub problem: String,
}

impl Invalid {
    pub fn new(key: impl Into<String>, problem: impl Into<String>) -> Self {
        Self { key: key.into(), problem: problem.into() }
    }

    /// The same problem with the key placed in its pipeline table (`locate.max_chi2`).
    pub fn in_table(mut self, table: &str) -> Self {
        self.key = format!("{table}.{}", self.key);
        self
    }

    /// The command-line flag that sets this key (`max_chi2` → `--max-chi2`; `diameters[1]` →
    /// `--diameters`).
    pub fn flag(&self) -> String {
        let base = self.key.rsplit('.').next().unwrap_or(&self.key);
        let base = base.split('[').next().unwrap_or(base);
        format!("--{}", base.replace('_', "-"))
    }

    /// The one-line message for the command line: `--max-chi2: must be > 0 (got -1)`.
    pub fn for_flag(&self) -> String {
        format!("{}: {}", self.flag(), self.problem)
    }
}

/// `v` is finite and > 0.
pub fn positive(key: &str, v: f64) -> Result<f64, Invalid> {
    if v.is_finite() && v > 0.0 { Ok(v) } else { Err(Invalid::new(key, format!("must be > 0 (got {v})"))) }
}

/// `v` is finite and ≥ 0.
pub fn non_negative(key: &str, v: f64) -> Result<f64, Invalid> {
    if v.is_finite() && v >= 0.0 { Ok(v) } else { Err(Invalid::new(key, format!("must be ≥ 0 (got {v})"))) }
}

/// `v` is finite and in (0, 1), [0, 1), (0, 1] or [0, 1] as `lo_open` / `hi_closed` say.
pub fn fraction(key: &str, v: f64, lo_open: bool, hi_closed: bool) -> Result<f64, Invalid> {
    let lo_ok = if lo_open { v > 0.0 } else { v >= 0.0 };
    let hi_ok = if hi_closed { v <= 1.0 } else { v < 1.0 };
    if v.is_finite() && lo_ok && hi_ok {
        Ok(v)
    } else {
        let range = format!("{}0, 1{}", if lo_open { "(" } else { "[" }, if hi_closed { "]" } else { ")" });
        Err(Invalid::new(key, format!("must be in {range} (got {v})")))
    }
}

/// A whole number ≥ `min`.
pub fn at_least(key: &str, v: usize, min: usize) -> Result<usize, Invalid> {
    if v >= min { Ok(v) } else { Err(Invalid::new(key, format!("must be ≥ {min} (got {v})"))) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_become_flags() {
        let e = Invalid::new("max_chi2", "must be > 0 (got -1)");
        assert_eq!(e.for_flag(), "--max-chi2: must be > 0 (got -1)");
        assert_eq!(e.clone().in_table("locate").to_string(), "locate.max_chi2: must be > 0 (got -1)");
        assert_eq!(Invalid::new("diameters[1]", "x").flag(), "--diameters");
        assert!(positive("a", f64::NAN).is_err());
        assert!(fraction("a", 1.0, true, false).is_err());
        assert!(fraction("a", 1.0, true, true).is_ok());
        assert_eq!(at_least("n", 0, 1).unwrap_err().problem, "must be ≥ 1 (got 0)");
    }
}
