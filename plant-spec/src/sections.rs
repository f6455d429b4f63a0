//! The experiment sections a plant reads: `[plant]`, `[protocol]`,
//! `[task]` (with `[task.success]`) and `[cost]`.
//!
//! ```toml
//! [plant]
//! binary = "sim-valve"    # the plant's program; every other key is the plant's own
//! kd = 3.5
//!
//! [protocol]
//! random_episodes = 1
//! learn_episodes = 4
//! horizon = 15
//!
//! [task]
//! action_max = [20.0]
//! start_mean = [10.0, 0.0]
//! start_std = [0.2, 1.0]
//!
//! [task.success]          # see crate::success
//! states = [0]
//! target = [90.0]
//! last = 5
//! measure = "mean_abs"
//! below = 3.0
//! unit = "°"
//!
//! [cost]
//! target = [90.0, 0.0]
//! weights = [0.01, 0.0]
//! ```

use crate::error::{FieldError, SpecError};
use crate::success::SuccessSpec;
use serde::{Deserialize, Serialize};

/// What `[plant]` said before plants registered themselves.
const LEGACY_KIND: &str = "`plant.kind` is no longer read: name the plant's program in \
    `plant.binary` (`kind = \"valve\"` is now `binary = \"sim-valve\"`, `kind = \"robotino\"` \
    `binary = \"sim-robotino\"`) and move its settings from `[plant.<kind>]` into `[plant]` itself";

/// `[plant]`: the plant's program and a table of its own settings.
///
/// `binary` is the only key anyone but the plant reads: a bare name is a
/// program next to `lab` (or on `PATH`), anything with a `/` a path. Every
/// other key of `[plant]` is in [`PlantSection::settings`], opaque to the
/// learner and to `lab`, which hand it to the plant (its `resolve`
/// subcommand, see [`crate::contract`]) and write back what it returns.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "toml::Table")]
pub struct PlantSection {
    /// The plant's program, e.g. `sim-valve`.
    pub binary: String,
    /// Everything else: the plant's own settings.
    #[serde(flatten)]
    pub settings: toml::Table,
}

impl TryFrom<toml::Table> for PlantSection {
    type Error = String;

    fn try_from(mut table: toml::Table) -> Result<Self, String> {
        match table.remove("binary") {
            Some(toml::Value::String(binary)) => Ok(Self {
                binary,
                settings: table,
            }),
            Some(other) => Err(format!(
                "`plant.binary` must be a string (the plant's program), not a {}",
                other.type_str()
            )),
            None if table.contains_key("kind") => Err(LEGACY_KIND.to_owned()),
            None => Err(
                "missing field `binary` in [plant]: the plant's program, e.g. `binary = \"sim-valve\"`"
                    .to_owned(),
            ),
        }
    }
}

/// The plant programs of the `[plant] kind`s that runs logged before
/// plants registered themselves.
const LEGACY_BINARIES: &[(&str, &str)] = &[("valve", "sim-valve"), ("robotino", "sim-robotino")];

/// Brings a *logged* experiment from before plants registered themselves
/// up to date, so old runs can still be re-learned and checked bit for bit:
/// `[plant] kind = "valve"` with its settings in `[plant.valve]` becomes
/// `[plant] binary = "sim-valve"` with those settings in `[plant]` itself
/// (and likewise for `robotino`). The learner reads no plant setting, so
/// the upgrade changes nothing it computes.
///
/// Returns the binary the legacy kind was mapped to, or `None` when
/// `doc` has no legacy `[plant]` (already current, or an unknown kind,
/// which the section's own parse then refuses with [`LEGACY_KIND`]'s
/// migration message). Experiment *files* are not upgraded silently: their
/// authors get that message instead.
pub fn upgrade_logged_plant(doc: &mut toml::Table) -> Option<&'static str> {
    let plant = doc.get_mut("plant")?.as_table_mut()?;
    if plant.contains_key("binary") {
        return None;
    }
    let kind = plant.get("kind")?.as_str()?.to_owned();
    let (_, binary) = LEGACY_BINARIES.iter().find(|(k, _)| *k == kind)?;
    plant.remove("kind");
    let settings = match plant.remove(&kind) {
        Some(toml::Value::Table(t)) => t,
        Some(other) => {
            // Not a settings table: put it back, the parse names it.
            plant.insert(kind, other);
            toml::Table::new()
        }
        None => toml::Table::new(),
    };
    for (key, value) in settings {
        plant.entry(key).or_insert(value);
    }
    plant.insert(
        "binary".to_owned(),
        toml::Value::String((*binary).to_owned()),
    );
    Some(binary)
}

impl PlantSection {
    /// `binary` is a usable program name: not empty, no surrounding
    /// whitespace, no NUL, not ending in `/`.
    pub fn validate(&self) -> Result<(), FieldError> {
        let b = &self.binary;
        if b.trim().is_empty() {
            return Err(FieldError::new("plant.binary", "is empty"));
        }
        if b.trim() != b || b.contains('\0') || b.ends_with('/') {
            return Err(FieldError::new(
                "plant.binary",
                format!("{b:?} is not a program name or path"),
            ));
        }
        Ok(())
    }
}

/// What kind of episode a horizon is asked for: random or learned. The
/// learner's `bus::EpisodeMode` implements it (feature `bus`).
pub trait EpisodeKind {
    /// A random episode (of [`Protocol::random_horizon`] steps).
    fn is_random(&self) -> bool;
}

#[cfg(feature = "bus")]
impl EpisodeKind for bus::EpisodeMode {
    fn is_random(&self) -> bool {
        matches!(self, bus::EpisodeMode::Random)
    }
}

/// `[protocol]`: `random_episodes` random episodes of `random_horizon`
/// steps (default `horizon`), then `learn_episodes` times {train, optimise,
/// run}, every learned episode `horizon` steps long (the horizon the policy
/// is optimised for too).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Protocol {
    /// Episodes with uniformly random actions (at least 1, unless the run
    /// starts from another run's data).
    pub random_episodes: u32,
    /// Learning iterations, each ending with one episode of the new policy.
    pub learn_episodes: u32,
    /// Steps per learned episode `H` (the rollout has `H + 1` states), and
    /// the prediction horizon of policy optimisation.
    pub horizon: u32,
    /// Steps per random episode; default `horizon`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub random_horizon: Option<u32>,
}

impl Protocol {
    /// Steps of a random episode.
    pub fn random_horizon(&self) -> u32 {
        self.random_horizon.unwrap_or(self.horizon)
    }

    /// Steps of an episode of `mode`.
    pub fn horizon_of<M: EpisodeKind>(&self, mode: M) -> u32 {
        if mode.is_random() {
            self.random_horizon()
        } else {
            self.horizon
        }
    }

    /// Both horizons in `1..=max_horizon` (the wire's bound,
    /// `bus::messages::MAX_HORIZON`), and the episodes countable
    /// (`random_episodes + learn_episodes` fits a `u32`).
    pub fn validate(&self, max_horizon: u32) -> Result<(), FieldError> {
        if self
            .random_episodes
            .checked_add(self.learn_episodes)
            .is_none()
        {
            return Err(FieldError::new(
                "protocol.learn_episodes",
                format!(
                    "random_episodes + learn_episodes = {} + {} exceeds {}",
                    self.random_episodes,
                    self.learn_episodes,
                    u32::MAX
                ),
            ));
        }
        for (field, h) in [
            ("protocol.horizon", self.horizon),
            ("protocol.random_horizon", self.random_horizon()),
        ] {
            if h == 0 || h > max_horizon {
                return Err(FieldError::new(
                    field,
                    format!("{h} is not in 1..={max_horizon}"),
                ));
            }
        }
        Ok(())
    }
}

/// `[task]`: action bounds, the start state distribution and the success
/// criterion.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Task {
    /// Actions lie in `[-action_max, action_max]`, one positive bound per
    /// action dimension (the sine squashing is symmetric).
    pub action_max: Vec<f64>,
    /// Mean of the start state, one entry per state dimension.
    pub start_mean: Vec<f64>,
    /// Standard deviations of the (diagonal) start state distribution the
    /// policy is optimised for.
    pub start_std: Vec<f64>,
    /// `[task.success]`: when an episode counts as a success, and its score
    /// ([`SuccessSpec`]). Absent: episodes are not scored.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub success: Option<SuccessSpec>,
}

/// `[cost]`: a saturating cost `1 - exp(-½ (x - target)ᵀ diag(w) (x - target))`,
/// or the sum of several with the same target (one `w` per term, e.g. a wide
/// and a peaked one), optionally with wrapped angle errors.
///
/// ```toml
/// [cost]
/// target = [90.0, 0.0]
/// weights = [0.01, 0.0]                          # one term
/// # weights = [[0.01, 0.0], [0.25, 0.0]]        # or a sum of terms
/// # wrap_angles = [2]                            # 0-based angle dimensions
/// ```
///
/// For a wrapped angle `θ` with goal `g` the cost sees the chord
/// `(sin θ − sin g, cos θ − cos g)` instead of `θ − g`, both components
/// weighted with that dimension's `w`: the squared chord `4 sin²((θ − g)/2)`
/// equals `(θ − g)²` to fourth order near the goal and is 2π-periodic
/// (PILCO's trigonometric augmentation, closed form at Gaussian states).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CostSpec {
    /// Goal state.
    pub target: Vec<f64>,
    /// Diagonal of `W` per term, non-negative (`1/σ_c²` per costed
    /// dimension, 0 elsewhere).
    pub weights: CostWeights,
    /// State dimensions whose error wraps at ±π (0-based, distinct).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub wrap_angles: Vec<usize>,
}

impl CostSpec {
    /// The real cost of one state, `c(x) = Σ_k 1 − exp(−½ Σ_i w_k[i] e_i²)`,
    /// with `e_i = x[i] − target[i]` and, for a wrapped angle, `e_i²` the
    /// squared chord `4 sin²((x[i] − target[i]) / 2)`: what a plant puts in
    /// its rollouts' `step_costs` (docs/protocol.md). NaN if `x` does not
    /// have one entry per target (so the rollout is refused, not scored).
    pub fn evaluate(&self, x: &[f64]) -> f64 {
        if x.len() != self.target.len() {
            return f64::NAN;
        }
        let sq: Vec<f64> = x
            .iter()
            .zip(&self.target)
            .enumerate()
            .map(|(i, (xi, gi))| {
                if self.wrap_angles.contains(&i) {
                    4.0 * ((xi - gi) / 2.0).sin().powi(2)
                } else {
                    (xi - gi) * (xi - gi)
                }
            })
            .collect();
        self.weights
            .terms()
            .iter()
            .map(|w| {
                let quad: f64 = w.iter().zip(&sq).map(|(w, e)| w * e).sum();
                // 1 − e^{−q/2} without cancellation near the goal.
                -(-0.5 * quad).exp_m1()
            })
            .sum()
    }
}

/// `cost.weights`: one diagonal, or one per term of a sum.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum CostWeights {
    /// A single saturating cost.
    One(Vec<f64>),
    /// A sum of saturating costs.
    Sum(Vec<Vec<f64>>),
}

impl CostWeights {
    /// The diagonals of the terms.
    pub fn terms(&self) -> Vec<&[f64]> {
        match self {
            CostWeights::One(w) => vec![w.as_slice()],
            CostWeights::Sum(ws) => ws.iter().map(Vec::as_slice).collect(),
        }
    }
}

/// `v` is not empty, has `len` entries if given (one per state dimension)
/// and only finite ones; the error names `field` (or `field[i]`).
pub fn check_vec(field: &str, v: &[f64], len: Option<usize>) -> Result<(), FieldError> {
    if v.is_empty() {
        return Err(FieldError::new(field, "is empty"));
    }
    if let Some(len) = len {
        if v.len() != len {
            return Err(FieldError::new(
                field,
                format!(
                    "has {} entries, expected {len} (one per state dimension)",
                    v.len()
                ),
            ));
        }
    }
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(FieldError::new(format!("{field}[{i}]"), "is not finite"));
    }
    Ok(())
}

/// The state dimension `[task]` and `[cost]` declare: the length most of
/// their per-state-dimension vectors (`task.start_mean`, `task.start_std`,
/// `cost.target`, `cost.weights`) have, `task.start_mean`'s on a tie; so a
/// length error names the vector that disagrees with the others.
pub fn state_dim_of(task: &Task, cost: &CostSpec) -> usize {
    let mut lens = vec![
        task.start_mean.len(),
        task.start_std.len(),
        cost.target.len(),
    ];
    lens.extend(cost.weights.terms().iter().map(|w| w.len()));
    let count = |l: usize| lens.iter().filter(|&&x| x == l).count();
    let first = task.start_mean.len();
    lens.iter()
        .copied()
        .max_by_key(|&l| (count(l), l == first))
        .unwrap_or(first)
}

/// Checks `[task]` (success criterion included) and `[cost]` against each
/// other and the protocol (already checked with [`Protocol::validate`]);
/// the error names the first bad field.
pub fn validate_sections(
    protocol: &Protocol,
    task: &Task,
    cost: &CostSpec,
) -> Result<(), FieldError> {
    let d = state_dim_of(task, cost);
    check_vec("task.start_mean", &task.start_mean, Some(d))?;
    check_vec("task.action_max", &task.action_max, None)?;
    if let Some(i) = task.action_max.iter().position(|&u| u <= 0.0) {
        return Err(FieldError::new(
            format!("task.action_max[{i}]"),
            format!("{} is not positive", task.action_max[i]),
        ));
    }
    check_vec("task.start_std", &task.start_std, Some(d))?;
    if let Some(i) = task.start_std.iter().position(|&s| s < 0.0) {
        return Err(FieldError::new(
            format!("task.start_std[{i}]"),
            "is negative",
        ));
    }
    if let Some(success) = &task.success {
        success.validate(d, protocol.horizon)?;
    }
    check_vec("cost.target", &cost.target, Some(d))?;
    let terms = cost.weights.terms();
    if terms.is_empty() {
        return Err(FieldError::new("cost.weights", "has no terms"));
    }
    for (k, w) in terms.iter().enumerate() {
        let field = match cost.weights {
            CostWeights::One(_) => "cost.weights".to_owned(),
            CostWeights::Sum(_) => format!("cost.weights[{k}]"),
        };
        check_vec(&field, w, Some(d))?;
        if let Some(i) = w.iter().position(|&w| w < 0.0) {
            return Err(FieldError::new(format!("{field}[{i}]"), "is negative"));
        }
        if w.iter().all(|&w| w == 0.0) {
            return Err(FieldError::new(field, "are all zero: nothing is costed"));
        }
    }
    for (k, &a) in cost.wrap_angles.iter().enumerate() {
        if a >= d {
            return Err(FieldError::new(
                format!("cost.wrap_angles[{k}]"),
                format!("{a} is not a state dimension (0..{d})"),
            ));
        }
        if cost.wrap_angles[..k].contains(&a) {
            return Err(FieldError::new(
                format!("cost.wrap_angles[{k}]"),
                format!("{a} is listed twice"),
            ));
        }
    }
    Ok(())
}

/// An experiment file as a plant sees it: `[plant]`, `[protocol]`,
/// `[task]` and `[cost]`. The other sections (the learner's `[model]` and
/// `[policy]`, `name`, `seed`) are ignored here; the learner checks them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlantView {
    /// The plant's program and settings.
    pub plant: PlantSection,
    /// Episodes and horizons.
    pub protocol: Protocol,
    /// Action bounds, start state, success criterion.
    pub task: Task,
    /// The cost the learner optimises.
    pub cost: CostSpec,
}

impl PlantView {
    /// Parses TOML text (a whole experiment file); `origin` names it in
    /// errors. Not validated: see [`PlantView::validate`].
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, SpecError> {
        toml::from_str(text).map_err(|e| SpecError::Parse {
            origin: origin.to_owned(),
            message: e.to_string(),
        })
    }

    /// Checks every section with horizons bounded by `max_horizon`
    /// (`bus::messages::MAX_HORIZON`).
    pub fn validate(&self, max_horizon: u32) -> Result<(), FieldError> {
        self.plant.validate()?;
        self.protocol.validate(max_horizon)?;
        validate_sections(&self.protocol, &self.task, &self.cost)
    }

    /// State dimension (`task.start_mean`).
    pub fn state_dim(&self) -> usize {
        self.task.start_mean.len()
    }

    /// Action dimension (`task.action_max`).
    pub fn action_dim(&self) -> usize {
        self.task.action_max.len()
    }

    /// `[plant]`'s settings as the plant's configuration type (a typo is
    /// an error naming the `plant` table and the field).
    pub fn settings_as<T: serde::de::DeserializeOwned>(&self) -> Result<T, FieldError> {
        toml::Value::Table(self.plant.settings.clone())
            .try_into()
            .map_err(|e: toml::de::Error| FieldError::new("plant", e.message().to_owned()))
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn cost_evaluates_sums_and_chords() {
        let valve = CostSpec {
            target: vec![90.0, 0.0],
            weights: CostWeights::One(vec![0.01, 0.0]),
            wrap_angles: vec![],
        };
        // sim-valve's cost at its start state (sim_valve::cost).
        let want = 1.0 - (-0.5f64 * 0.01 * 80.0 * 80.0).exp();
        assert!((valve.evaluate(&[10.0, 3.0]) - want).abs() < 1e-15);
        assert_eq!(valve.evaluate(&[90.0, 7.0]), 0.0);
        assert!(valve.evaluate(&[1.0]).is_nan());
        let pendulum = CostSpec {
            target: vec![0.0, 0.0],
            weights: CostWeights::Sum(vec![vec![2.0, 0.3], vec![8.0, 0.0]]),
            wrap_angles: vec![0],
        };
        let (theta, rate) = (3.0f64, 0.5f64);
        let chord2 = (theta.cos() - 1.0).powi(2) + theta.sin().powi(2);
        let want = (1.0 - (-0.5 * (2.0 * chord2 + 0.3 * rate * rate)).exp())
            + (1.0 - (-0.5 * 8.0 * chord2).exp());
        assert!((pendulum.evaluate(&[theta, rate]) - want).abs() < 1e-14);
        let turned = pendulum.evaluate(&[theta + std::f64::consts::TAU, rate]);
        assert!((turned - want).abs() < 1e-12);
    }

    const VIEW: &str = r#"
name = "x"
[plant]
binary = "sim-valve"
kd = 3.5
[protocol]
random_episodes = 1
learn_episodes = 4
horizon = 15
[task]
action_max = [20.0]
start_mean = [10.0, 0.0]
start_std = [0.2, 1.0]
[cost]
target = [90.0, 0.0]
weights = [0.01, 0.0]
[model]
mean = "linear"
"#;

    #[test]
    fn a_logged_legacy_plant_is_upgraded_and_a_current_one_left_alone() {
        let mut doc: toml::Table = toml::from_str(
            "[plant]\nkind = \"valve\"\n[plant.valve]\ndt = 0.2\nnoise_std = [0.5]\n",
        )
        .unwrap();
        assert_eq!(upgrade_logged_plant(&mut doc), Some("sim-valve"));
        let plant: PlantSection = doc["plant"].clone().try_into().unwrap();
        assert_eq!(plant.binary, "sim-valve");
        assert_eq!(plant.settings.get("dt"), Some(&toml::Value::Float(0.2)));
        assert!(!plant.settings.contains_key("valve") && !plant.settings.contains_key("kind"));
        // Current, unknown, or no plant: untouched.
        for text in [
            "[plant]\nbinary = \"sim-valve\"\n",
            "[plant]\nkind = \"pendulum\"\n",
            "[task]\n",
        ] {
            let mut doc: toml::Table = toml::from_str(text).unwrap();
            let before = doc.clone();
            assert_eq!(upgrade_logged_plant(&mut doc), None, "{text}");
            assert_eq!(doc, before);
        }
    }

    #[test]
    fn a_view_ignores_the_learners_sections_and_keeps_the_plants_settings() {
        let v = PlantView::from_toml_str(VIEW, "t").unwrap();
        v.validate(10_000).unwrap();
        assert_eq!(v.plant.binary, "sim-valve");
        assert_eq!(v.plant.settings["kd"].as_float(), Some(3.5));
        assert!(!v.plant.settings.contains_key("binary"));
        // Serialised, `binary` comes back in [plant].
        let text = toml::to_string(&v).unwrap();
        assert_eq!(PlantView::from_toml_str(&text, "again").unwrap(), v);
        let e = v.protocol.validate(10).unwrap_err();
        assert_eq!(e.field, "protocol.horizon");
    }

    #[test]
    fn the_old_plant_kind_gets_a_migration_message() {
        let old = VIEW.replace("binary = \"sim-valve\"", "kind = \"valve\"");
        let err = PlantView::from_toml_str(&old, "t").unwrap_err().to_string();
        assert!(
            err.contains("plant.kind") && err.contains("binary = \"sim-valve\""),
            "{err}"
        );
        let none = VIEW.replace("binary = \"sim-valve\"", "");
        let err = PlantView::from_toml_str(&none, "t")
            .unwrap_err()
            .to_string();
        assert!(err.contains("binary"), "{err}");
        let bad = VIEW.replace("\"sim-valve\"", "3");
        let err = PlantView::from_toml_str(&bad, "t").unwrap_err().to_string();
        assert!(err.contains("plant.binary"), "{err}");
        for b in ["\"\"", "\" x\"", "\"dir/\""] {
            let v = PlantView::from_toml_str(&VIEW.replace("\"sim-valve\"", b), "t").unwrap();
            assert_eq!(v.validate(100).unwrap_err().field, "plant.binary", "{b}");
        }
    }
}
