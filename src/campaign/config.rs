//! Campaign files: several experiments in one TOML file. Each experiment is a pipeline — the
//! campaign's `[base]` tables (or a pipeline file it names) with the experiment's own tables merged
//! over them key by key — validated by [`Pipeline::validate`] before anything runs, so an error names
//! the campaign file, the experiment and the key.

use crate::pipeline::config::{ConfigError, Pipeline, PipelineFile};
use crate::settings::{self, Invalid};
use crate::theory::fit::ModelChoice;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use toml::{Table, Value};

/// `[cross]`: settings of the cross-experiment stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CrossParams {
    /// Segregation time: the last time a centre of mass is farther than this fraction of its total
    /// travel from its final value (the definition the theory's t_s(Φ) uses too).
    pub tolerance: f64,
    /// Last frames averaged for a final centre of mass.
    pub final_window: usize,
    /// Resamples of the wild bootstrap (the spheres' random motion flipped in sign) for the error
    /// bars of t_s.
    pub bootstrap: usize,
    pub seed: u64,
    /// S_r/D_r held in the fit of t_s(Φ) (the times alone hardly separate S_r from D_r); default:
    /// the median of the experiments' profile fits where D_r is determined.
    pub ratio: Option<f64>,
    /// Flux model(s) fitted to t_s(Φ).
    pub model: ModelChoice,
    /// A species with at most this many spheres per cycle is an intruder (Φ = 0⁺ or 100⁻): its own
    /// trajectory defines t_s, and the other species' centre of mass, which hardly moves, does not.
    pub intruder_max: usize,
}

impl Default for CrossParams {
    fn default() -> Self {
        Self {
            tolerance: 0.1,
            final_window: 3,
            bootstrap: 200,
            seed: 1,
            ratio: None,
            model: ModelChoice::Auto,
            intruder_max: 2,
        }
    }
}

impl CrossParams {
    pub fn validate(&self) -> Result<(), Invalid> {
        settings::fraction("tolerance", self.tolerance, true, false)?;
        if self.final_window == 0 {
            return Err(Invalid::new("final_window", "must be ≥ 1"));
        }
        if self.bootstrap < 20 {
            return Err(Invalid::new(
                "bootstrap",
                format!("must be ≥ 20 resamples (got {})", self.bootstrap),
            ));
        }
        if let Some(r) = self.ratio {
            settings::positive("ratio", r)?;
        }
        Ok(())
    }
}

/// One experiment of a campaign, validated.
#[derive(Debug, Clone)]
pub struct Experiment {
    /// Its name: its output folder under the campaign's `experiments/`.
    pub name: String,
    /// Label in tables and figures (default: the name).
    pub label: String,
    /// Global small fraction Φ as given; None: measured from the first cycle's spheres.
    pub phi: Option<f64>,
    pub pipeline: Pipeline,
}

/// A validated campaign.
#[derive(Debug, Clone)]
pub struct Campaign {
    pub file: PathBuf,
    pub name: String,
    /// Default output folder (resolved against the campaign file's folder).
    pub out: PathBuf,
    pub cross: CrossParams,
    pub experiments: Vec<Experiment>,
}

/// Is this TOML text a campaign (it has `[[experiment]]` tables) rather than a pipeline?
pub fn is_campaign(text: &str) -> bool {
    text.parse::<Table>().is_ok_and(|t| t.contains_key("experiment"))
}

fn bad(file: &Path, key: impl Into<String>, problem: impl Into<String>) -> ConfigError {
    ConfigError::Invalid { file: file.to_path_buf(), key: key.into(), problem: problem.into() }
}

/// `over` merged into `base`: tables key by key, anything else replaced.
fn merge(base: &mut Table, over: &Table) {
    for (k, v) in over {
        match (base.get_mut(k), v) {
            (Some(Value::Table(b)), Value::Table(o)) => merge(b, o),
            _ => {
                base.insert(k.clone(), v.clone());
            }
        }
    }
}

impl Campaign {
    pub fn load(file: &Path) -> Result<Campaign, ConfigError> {
        let text = std::fs::read_to_string(file)
            .map_err(|source| ConfigError::Read { file: file.to_path_buf(), source })?;
        Self::parse(file, &text)
    }

    pub fn parse(file: &Path, text: &str) -> Result<Campaign, ConfigError> {
        let mut top: Table = text.parse().map_err(|e: toml::de::Error| {
            let (line, column) = crate::pipeline::config::line_col(text, e.span().map_or(0, |s| s.start));
            ConfigError::Parse {
                file: file.to_path_buf(),
                line,
                column,
                message: e.message().trim().replace('\n', " "),
            }
        })?;
        let folder = file.parent().map(Path::to_path_buf).unwrap_or_default();
        let string = |top: &mut Table, key: &str| match top.remove(key) {
            Some(Value::String(s)) if !s.trim().is_empty() => Ok(s),
            Some(_) => Err(bad(file, key, "must be a non-empty string")),
            None => Err(bad(file, key, "missing")),
        };
        let campaign_name = string(&mut top, "name")?;
        let out = folder.join(string(&mut top, "out")?);
        let cross: CrossParams = match top.remove("cross") {
            Some(v) => v.try_into().map_err(|e: toml::de::Error| bad(file, "cross", e.message().trim()))?,
            None => CrossParams::default(),
        };
        cross.validate().map_err(|e| {
            let e = e.in_table("cross");
            bad(file, e.key, e.problem)
        })?;
        let base = match top.remove("base") {
            Some(Value::Table(t)) => t,
            Some(_) => return Err(bad(file, "base", "must be a table of pipeline settings")),
            None => Table::new(),
        };
        let Some(Value::Array(list)) = top.remove("experiment") else {
            return Err(bad(file, "experiment", "must be a list of [[experiment]] tables"));
        };
        if let Some(k) = top.keys().next() {
            return Err(bad(
                file,
                k.as_str(),
                "unknown key (a campaign has name, out, [cross], [base], [[experiment]])",
            ));
        }
        if list.is_empty() {
            return Err(bad(file, "experiment", "a campaign needs at least one experiment"));
        }
        let mut experiments: Vec<Experiment> = Vec::new();
        for (i, v) in list.into_iter().enumerate() {
            let Value::Table(mut t) = v else {
                return Err(bad(file, format!("experiment[{i}]"), "must be a table"));
            };
            let name = match t.remove("name") {
                Some(Value::String(s))
                    if !s.is_empty()
                        && s.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-') =>
                {
                    s
                }
                _ => {
                    return Err(bad(
                        file,
                        format!("experiment[{i}].name"),
                        "missing or not a folder name (letters, digits, _ and -)",
                    ));
                }
            };
            let at = format!("experiment.{name}");
            if experiments.iter().any(|e| e.name == name) {
                return Err(bad(file, format!("{at}.name"), "used by two experiments"));
            }
            let label = match t.remove("label") {
                Some(Value::String(s)) => s,
                Some(_) => return Err(bad(file, format!("{at}.label"), "must be a string")),
                None => name.clone(),
            };
            let phi = match t.remove("phi") {
                Some(Value::Float(f)) => Some(f),
                Some(Value::Integer(n)) => Some(n as f64),
                Some(_) => return Err(bad(file, format!("{at}.phi"), "must be a number")),
                None => None,
            };
            if let Some(f) = phi {
                settings::fraction("phi", f, true, true)
                    .map_err(|e| bad(file, format!("{at}.phi"), e.problem))?;
            }
            // The experiment's base: a pipeline file it names (its paths relative to it) or [base].
            let (mut table, anchor) = match t.remove("pipeline") {
                Some(Value::String(p)) => {
                    let path = folder.join(p);
                    let text = std::fs::read_to_string(&path)
                        .map_err(|source| ConfigError::Read { file: path.clone(), source })?;
                    let table: Table = text.parse().map_err(|e: toml::de::Error| {
                        bad(&path, "", e.message().trim().replace('\n', " "))
                    })?;
                    (table, path)
                }
                Some(_) => return Err(bad(file, format!("{at}.pipeline"), "must be a path")),
                None => (base.clone(), file.to_path_buf()),
            };
            merge(&mut table, &t);
            // The pipeline's name is part of its output folder's identity: the campaign's and its own.
            table.insert("name".into(), Value::String(format!("{campaign_name}:{name}")));
            // Its output folder is the campaign's to choose (set below); `out` must parse.
            table.insert("out".into(), Value::String(".".into()));
            let raw: PipelineFile = Value::Table(table)
                .try_into()
                .map_err(|e: toml::de::Error| bad(file, at.clone(), e.message().trim().replace('\n', " ")))?;
            let mut pipeline = Pipeline::validate(&anchor, raw).map_err(|e| match e {
                ConfigError::Invalid { key, problem, .. } => bad(file, format!("{at}.{key}"), problem),
                ConfigError::Geometry { key, source, .. } => {
                    bad(file, format!("{at}.{key}"), source.to_string())
                }
                ConfigError::Stats { source, .. } => bad(file, format!("{at}.stats"), source.to_string()),
                other => other,
            })?;
            pipeline.out = out.join("experiments").join(&name);
            experiments.push(Experiment { name, label, phi, pipeline });
        }
        Ok(Campaign { file: file.to_path_buf(), name: campaign_name, out, cross, experiments })
    }
}
