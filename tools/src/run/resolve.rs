//! Resolving the scenario for `se3 run`: the file (or the built-in default)
//! plus the command-line overrides, validated as a whole before any process
//! starts, and written back as the one resolved file every child reads.
//!
//! The process stack's own tables are `[sensors]`, `[estimator]` and `[stack]`
//! (the process crates' configs); `[run]` is written by the launcher only (the
//! values a child cannot resolve itself: the seed, the duration after
//! `--duration`, the initial state projected onto SO(3)).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use se3_estimator::config::{EstimatorConfig, EstimatorKind, SensorConfig};
use se3_node::config::RunSection;
#[cfg(test)]
use se3_node::config::StackConfig;
use se3_node::config::StackParams;

use crate::cli::{ControllerChoice, ScenarioArgs};
use crate::scenario::Scenario;

/// The resolved run configuration.
#[derive(Clone, Debug)]
pub struct Resolved {
    /// The in-process view (controller, plant, reference, initial state, sim).
    pub scenario: Scenario,
    pub sensors: SensorConfig,
    pub estimator: EstimatorConfig,
    pub stack: StackParams,
    pub run: RunSection,
    /// The resolved file's content, as written for the children.
    pub table: toml::Table,
}

impl Resolved {
    /// Whether the estimator forwards the truth (ideal-sensor runs).
    pub fn passthrough(&self) -> bool {
        self.estimator.kind == EstimatorKind::Passthrough
    }

    /// Writes the resolved file.
    pub fn write(&self, path: &Path) -> Result<()> {
        let text = toml::to_string(&self.table).context("cannot serialise the resolved config")?;
        std::fs::write(path, text)
            .with_context(|| format!("cannot write the resolved config {}", path.display()))
    }
}

fn table_mut<'a>(t: &'a mut toml::Table, name: &str) -> Result<&'a mut toml::Table> {
    let v = t
        .entry(name.to_string())
        .or_insert_with(|| toml::Value::Table(toml::Table::new()));
    v.as_table_mut()
        .with_context(|| format!("[{name}] must be a table"))
}

fn set(t: &mut toml::Table, section: &str, key: &str, value: toml::Value) -> Result<()> {
    table_mut(t, section)?.insert(key.to_string(), value);
    Ok(())
}

/// Command-line values that end up in the resolved file.
#[derive(Clone, Debug, Default)]
pub struct Overrides {
    pub seed: Option<u64>,
    pub instance: Option<String>,
    pub iceoryx_prefix: Option<String>,
    /// `--plant`: `stack.plant`.
    pub plant: Option<String>,
    /// `--mission`: the mission file, flown by se3-commander from the ground.
    pub mission: Option<PathBuf>,
    /// `--bridge`: the Zenoh bridge's file (its `[bridge]` table).
    pub bridge: Option<PathBuf>,
}

/// The scenario `se3 run` flies without `--config`.
pub const DEFAULT_STACK_CONFIG: &str = include_str!("../../../config/stack.toml");

/// Reads, overrides and validates; nothing is started.
pub fn resolve(scenario_args: &ScenarioArgs, overrides: &Overrides) -> Result<Resolved> {
    let (text, origin) = match &scenario_args.config {
        Some(path) => (
            crate::scenario::read_config_text(path)?,
            path.display().to_string(),
        ),
        // The paper's simulation with every disturbance it lists (mass error, delayed
        // and noisy sampled measurements, actuator limits): config/stack.toml.
        None => (
            DEFAULT_STACK_CONFIG.to_string(),
            "(built-in default: config/stack.toml)".to_string(),
        ),
    };
    resolve_text(&text, &origin, scenario_args, overrides)
}

/// As [`resolve`], from TOML text.
pub fn resolve_text(
    text: &str,
    origin: &str,
    args: &ScenarioArgs,
    overrides: &Overrides,
) -> Result<Resolved> {
    let mut table: toml::Table =
        toml::from_str(text).with_context(|| format!("invalid config {origin}"))?;
    if table.contains_key("run") {
        bail!(
            "invalid config {origin}: [run] is written by `se3 run` itself; set the duration in [sim] or with --duration"
        );
    }
    // Command-line overrides, applied to the file so that the children see them.
    if let Some(d) = args.duration {
        if !(d.is_finite() && d > 0.0) {
            bail!("--duration must be a positive number of seconds, got {d}");
        }
        set(&mut table, "sim", "duration_s", toml::Value::Float(d))?;
    }
    if args.no_integral {
        set(
            &mut table,
            "controller",
            "integral",
            toml::Value::Boolean(false),
        )?;
    }
    if let Some(c) = args.controller {
        let kind = match c {
            ControllerChoice::Lefeber => "lefeber",
            ControllerChoice::Lee => "lee",
        };
        set(
            &mut table,
            "controller",
            "kind",
            toml::Value::String(kind.to_string()),
        )?;
    }
    if let Some(i) = &overrides.instance {
        set(
            &mut table,
            "stack",
            "instance",
            toml::Value::String(i.clone()),
        )?;
    }
    if let Some(p) = &overrides.iceoryx_prefix {
        set(
            &mut table,
            "stack",
            "iceoryx_prefix",
            toml::Value::String(p.clone()),
        )?;
    }
    if let Some(p) = &overrides.plant {
        set(&mut table, "stack", "plant", toml::Value::String(p.clone()))?;
    }
    if let Some(path) = &overrides.mission {
        apply_mission(&mut table, path)?;
    }
    if let Some(path) = &overrides.bridge {
        apply_bridge(&mut table, path)?;
    }
    // The whole file, the stack's tables included, is validated by `Scenario`.
    let resolved_text = toml::to_string(&table).context("cannot re-serialise the config")?;
    let scenario = Scenario::from_toml(&resolved_text, origin)?;
    // The stack has one IMU sample per tick: the estimator's nominal rate (its
    // buffer and its time tolerance) must be the control rate.
    let (imu, control) = (scenario.estimator.imu_rate_hz, scenario.sim.control_rate_hz);
    if (imu - control).abs() > 1e-9 * control {
        bail!(
            "invalid config {origin}: estimator.imu_rate_hz = {imu} must equal sim.control_rate_hz = {control} \
             (one IMU sample per tick)"
        );
    }
    let sensors = scenario.sensors.clone();
    let estimator = scenario.estimator.clone();
    let stack = scenario
        .stack
        .validate()
        .with_context(|| format!("invalid config {origin}"))?;
    let initial = scenario.initial.state().map_err(|(field, message)| {
        anyhow::anyhow!("invalid config {origin}: {field} {message}")
    })?;
    let run = RunSection {
        control_rate_hz: scenario.sim.control_rate_hz,
        seed: overrides.seed.unwrap_or(0),
        duration_s: scenario.sim.duration_s,
        ..RunSection::default()
    }
    .with_initial_state(&initial);
    run.validate()
        .with_context(|| format!("invalid config {origin}"))?;
    table.insert(
        "run".to_string(),
        toml::Value::try_from(&run).context("cannot serialise [run]")?,
    );
    Ok(Resolved {
        scenario,
        sensors,
        estimator,
        stack,
        run,
        table,
    })
}

/// `--mission FILE`: the file becomes `[mission]`, the reference the commander's
/// (`reference.kind = "commander"`), the ground plane on (`plant.ground.enabled`, unless the
/// scenario sets it), and the start landed: at rest, level, heading north, on the ground under
/// `[initial].position_m`'s north and east (the origin when the scenario has no `[initial]`).
fn apply_mission(table: &mut toml::Table, path: &Path) -> Result<()> {
    let text = crate::scenario::read_config_text(path)?;
    let mission: toml::Table = toml::from_str(&text)
        .with_context(|| format!("invalid mission file {}", path.display()))?;
    if table.contains_key("mission") {
        bail!(
            "--mission {}: the scenario has a [mission] table already; give one of them",
            path.display()
        );
    }
    table.insert("mission".to_string(), toml::Value::Table(mission));
    let mut reference = toml::Table::new();
    reference.insert("kind".into(), toml::Value::String("commander".into()));
    table.insert("reference".to_string(), toml::Value::Table(reference));
    let ground = table_mut(table_mut(table, "plant")?, "ground")?;
    ground
        .entry("enabled")
        .or_insert(toml::Value::Boolean(true));
    let height = ground
        .get("height_m")
        .and_then(toml::Value::as_float)
        .unwrap_or(0.0);
    let pad = table
        .get("initial")
        .and_then(|i| i.get("position_m"))
        .and_then(toml::Value::as_array)
        .map(|p| [0, 1].map(|i| p.get(i).and_then(toml::Value::as_float).unwrap_or(0.0)))
        .unwrap_or([0.0, 0.0]);
    let vec = |v: [f64; 3]| toml::Value::Array(v.map(toml::Value::Float).to_vec());
    let mut initial = toml::Table::new();
    initial.insert("position_m".into(), vec([pad[0], pad[1], height]));
    initial.insert("velocity_body_m_s".into(), vec([0.0; 3]));
    initial.insert("angular_velocity_rad_s".into(), vec([0.0; 3]));
    initial.insert(
        "attitude_rows".into(),
        toml::Value::Array(
            [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
                .map(vec)
                .to_vec(),
        ),
    );
    table.insert("initial".to_string(), toml::Value::Table(initial));
    Ok(())
}

/// `--bridge FILE`: the file's `[bridge]` table (or the whole file, if it has none)
/// becomes the run's `[bridge]`; a relative `zenoh_config` is taken from the file's
/// directory (the resolved file lives elsewhere).
fn apply_bridge(table: &mut toml::Table, path: &Path) -> Result<()> {
    let text = crate::scenario::read_config_text(path)?;
    let mut file: toml::Table =
        toml::from_str(&text).with_context(|| format!("invalid bridge file {}", path.display()))?;
    let mut bridge = match file.remove("bridge") {
        Some(toml::Value::Table(t)) if file.is_empty() => t,
        Some(_) => bail!(
            "--bridge {}: a [bridge] table and nothing else, or the table's keys alone",
            path.display()
        ),
        None => file,
    };
    if table.contains_key("bridge") {
        bail!(
            "--bridge {}: the scenario has a [bridge] table already; give one of them",
            path.display()
        );
    }
    if let Some(toml::Value::String(z)) = bridge.get("zenoh_config") {
        let z = Path::new(z);
        if z.is_relative() {
            let dir = path.parent().unwrap_or(Path::new("."));
            let abs = std::path::absolute(dir.join(z))
                .with_context(|| format!("bridge.zenoh_config = {:?}", z.display()))?;
            bridge.insert(
                "zenoh_config".to_string(),
                toml::Value::String(abs.display().to_string()),
            );
        }
    }
    table.insert("bridge".to_string(), toml::Value::Table(bridge));
    Ok(())
}

/// Where the resolved file goes: the temp dir, per instance and launcher pid.
pub fn resolved_path(instance: &str) -> PathBuf {
    std::env::temp_dir().join(format!("se3-run-{instance}-{}.toml", std::process::id()))
}

/// The files of one run (the resolved config, a driver's epoch file), removed
/// when the guard is dropped: on every way out of the launcher but SIGKILL,
/// which [`remove_stale_run_files`] covers on the next start.
pub struct RunFiles {
    files: Vec<PathBuf>,
}

impl RunFiles {
    pub fn new(config: PathBuf, epoch: Option<PathBuf>) -> Self {
        Self {
            files: std::iter::once(config).chain(epoch).collect(),
        }
    }
}

impl Drop for RunFiles {
    fn drop(&mut self) {
        for f in &self.files {
            let _ = std::fs::remove_file(f);
        }
    }
}

/// The launcher pid in the name of a run file `se3-run-<instance>-<pid>.toml`
/// (or `.driver-epoch`), if it is one.
pub fn run_file_pid(name: &str) -> Option<u32> {
    let stem = name
        .strip_prefix("se3-run-")?
        .strip_suffix(".toml")
        .or_else(|| name.strip_prefix("se3-run-")?.strip_suffix(".driver-epoch"))?;
    let (_instance, pid) = stem.rsplit_once('-')?;
    pid.parse().ok()
}

/// Whether a process `pid` exists.
pub fn pid_alive(pid: u32) -> bool {
    Path::new(&format!("/proc/{pid}")).exists()
}

/// Removes the run files in the temp dir that launchers killed by SIGKILL
/// left: only those whose pid (in the name) is no longer a process.
pub fn remove_stale_run_files() {
    let dir = std::env::temp_dir();
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return;
    };
    for entry in entries.flatten() {
        let name = entry.file_name();
        let Some(pid) = name.to_str().and_then(run_file_pid) else {
            continue;
        };
        if !pid_alive(pid) && std::fs::remove_file(entry.path()).is_ok() {
            tracing::info!(
                "removed {} (left by launcher pid {pid}, which is gone)",
                entry.path().display()
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args() -> ScenarioArgs {
        ScenarioArgs {
            config: None,
            duration: None,
            no_integral: false,
            controller: None,
        }
    }

    #[test]
    fn the_default_is_the_paper_scenario_with_noisy_sensors() {
        let r = resolve_text("", "t", &args(), &Overrides::default()).expect("valid");
        assert!(!r.sensors.ideal);
        assert!(!r.passthrough());
        assert_eq!(r.stack.instance, "default");
        assert_eq!(r.run.duration_s, 30.0);
        assert_eq!(
            r.run.initial_state().expect("state"),
            r.scenario.initial.state().expect("state")
        );
    }

    #[test]
    fn overrides_reach_the_resolved_file() {
        let a = ScenarioArgs {
            duration: Some(2.5),
            no_integral: true,
            controller: Some(ControllerChoice::Lee),
            ..args()
        };
        let o = Overrides {
            seed: Some(9),
            instance: Some("x1".into()),
            iceoryx_prefix: None,
            plant: Some("mavlink".into()),
            mission: None,
            bridge: None,
        };
        let r = resolve_text("[sensors]\nideal = true\n", "t", &a, &o).expect("valid");
        let text = toml::to_string(&r.table).expect("toml");
        let back = se3_node::config::ResolvedConfig::parse(&text, "back").expect("parse");
        let run: RunSection = back.section("run").expect("run");
        assert_eq!((run.duration_s, run.seed), (2.5, 9));
        assert_eq!(r.stack.plant, se3_node::config::PlantChoice::Mavlink);
        let stack: StackConfig = back.section("stack").expect("stack");
        assert_eq!(stack.instance, "x1");
        let c: se3_controller::config::ControllerConfig =
            back.section("controller").expect("controller");
        assert!(!c.integral);
        assert_eq!(c.kind_name(), "lee");
        let s: SensorConfig = back.section("sensors").expect("sensors");
        assert!(s.ideal);
    }

    #[test]
    fn an_imu_rate_other_than_the_control_rate_is_refused() {
        let e = resolve_text(
            "[sim]\ncontrol_rate_hz = 1000.0\n",
            "t",
            &args(),
            &Overrides::default(),
        )
        .expect_err("mismatch");
        assert!(e.to_string().contains("estimator.imu_rate_hz = 500"), "{e}");
        resolve_text(
            "[sim]\ncontrol_rate_hz = 1000.0\n[estimator]\nimu_rate_hz = 1000.0\n",
            "t",
            &args(),
            &Overrides::default(),
        )
        .expect("matching rates");
    }

    #[test]
    fn run_files_are_recognised_by_the_pid_in_their_name() {
        assert_eq!(run_file_pid("se3-run-default-1234.toml"), Some(1234));
        assert_eq!(run_file_pid("se3-run-my-inst-77.driver-epoch"), Some(77));
        assert_eq!(run_file_pid("se3-run-default-x.toml"), None);
        assert_eq!(run_file_pid("other-1.toml"), None);
        assert_eq!(run_file_pid("se3-run-default-12.txt"), None);
    }

    #[test]
    fn a_dead_launchers_run_file_is_removed_and_a_live_ones_kept() {
        // A pid that is no process: above the kernel's pid_max.
        let dead = 999_999_999u32;
        assert!(!pid_alive(dead));
        let tmp = std::env::temp_dir();
        let stale = tmp.join(format!("se3-run-stalecheck-{dead}.toml"));
        let live = tmp.join(format!("se3-run-stalecheck-{}.toml", std::process::id()));
        std::fs::write(&stale, "").expect("write");
        std::fs::write(&live, "").expect("write");
        remove_stale_run_files();
        assert!(!stale.exists(), "left by a dead launcher: removed");
        assert!(live.exists(), "a live launcher's file is kept");
        drop(RunFiles::new(live.clone(), None));
        assert!(!live.exists(), "the guard removes its files");
    }

    #[test]
    fn bad_values_in_the_stack_tables_are_refused_with_their_name() {
        let err = resolve_text(
            "[stack]\ncommand_timeout_ms = 0\n",
            "f.toml",
            &args(),
            &Overrides::default(),
        )
        .expect_err("bad");
        assert!(
            format!("{err:#}").contains("stack.command_timeout_ms"),
            "{err:#}"
        );
        let err = resolve_text(
            "[sensors.position]\nrate_hz = 0\n",
            "f.toml",
            &args(),
            &Overrides::default(),
        )
        .expect_err("bad");
        assert!(
            format!("{err:#}").contains("sensors.position.rate_hz"),
            "{err:#}"
        );
        let err = resolve_text(
            "[estimator]\nkind = \"magic\"\n",
            "f.toml",
            &args(),
            &Overrides::default(),
        )
        .expect_err("bad");
        assert!(
            format!("{err:#}").contains("unknown variant `magic`"),
            "{err:#}"
        );
        let err = resolve_text(
            "[run]\nseed = 1\n",
            "f.toml",
            &args(),
            &Overrides::default(),
        )
        .expect_err("bad");
        assert!(format!("{err:#}").contains("[run]"), "{err:#}");
    }

    #[test]
    fn a_bridge_file_becomes_the_bridge_table_with_its_zenoh_config_beside_it() {
        let dir = std::env::temp_dir().join(format!("se3-resolve-bridge-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let file = dir.join("bridge.toml");
        std::fs::write(
            &file,
            "zenoh_config = \"z.json5\"\n[telemetry]\nimu = 5.0\n",
        )
        .expect("write");
        let o = Overrides {
            bridge: Some(file.clone()),
            ..Overrides::default()
        };
        let r = resolve_text("", "t", &args(), &o).expect("valid");
        let b = r.scenario.bridge.as_ref().expect("a [bridge] table");
        assert_eq!(
            b.get("zenoh_config").and_then(toml::Value::as_str),
            Some(dir.join("z.json5").display().to_string().as_str())
        );
        assert!(b.get("telemetry").is_some());
        // The same keys under a [bridge] header are the same table.
        std::fs::write(&file, "[bridge]\ninsecure = true\n").expect("write");
        let r = resolve_text("", "t", &args(), &o).expect("valid");
        assert!(
            r.scenario
                .bridge
                .as_ref()
                .and_then(|b| b.get("insecure"))
                .is_some()
        );
        // Not two of them.
        let e = resolve_text("[bridge]\ninsecure = true\n", "t", &args(), &o).expect_err("two");
        assert!(format!("{e:#}").contains("already"), "{e:#}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
