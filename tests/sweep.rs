//! Experiment files, planning, the sweep runner and its report: a tiny grid runs end to end, a
//! sweep killed with SIGKILL resumes to the same results, plans are deterministic and seeds follow
//! a cell's identity, `run-cell` takes its index from the scheduler, and malformed experiment files
//! fail with the field named.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use idp3::experiment::plan::{plan, Plan};
use idp3::experiment::report::{mean_ci95, paper_rate, t95};
use idp3::experiment::{Experiment, Profile};
use idp3::policy::PolicyConfig;

fn exe() -> &'static str {
    env!("CARGO_BIN_EXE_idp3")
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("idp3-sweep-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Three methods in one setting at a budget that runs in seconds: one demonstration of one round,
/// a few training steps with a checkpoint every two, a 45-step evaluation. The third method is
/// the image baseline with pretrained weights from an unset variable: skipped, with a note. DP3
/// makes the demonstrations record its world-frame cloud from the head camera.
const TINY: &str = r#"
name = "tiny"
title = "Tiny"
[profile.cpu]
demo_rounds = 1
demo_max_seconds = 40
train_steps = 8
batch_size = 4
checkpoint_every = 2
eval_episodes = 1
eval_steps = 45
[profile.paper]
demo_rounds = 20
train_steps = 3000
batch_size = 64
eval_episodes = 3
eval_steps = 1000

[[method]]
name = "Linear"
policy = "idp3"
encoder = "linear"
points = 256
horizon = 8
paper = { "1st-1" = "15/34" }

[[method]]
name = "iDP3"
policy = "idp3"
points = 256
paper = { "1st-1" = "21/38" }

[[method]]
name = "DP (R3M frozen)"
policy = "dp"
pretrained = { env = "IDP3_TEST_WEIGHTS_THAT_ARE_NOT_SET", mode = "frozen" }

[[method]]
name = "DP3"
policy = "dp3"
horizon = 4

[[setting]]
name = "1st-1"
task = "pick_place"
view = "ego"
demos = 1
"#;

fn write_tiny(dir: &Path) -> PathBuf {
    let f = dir.join("tiny.toml");
    std::fs::write(&f, TINY).unwrap();
    f
}

fn tiny_plan() -> Plan {
    let e = Experiment::parse(TINY, "tiny.toml", Path::new(".")).unwrap();
    plan(&e, Profile::Cpu, Path::new("."), "tiny.toml").unwrap()
}

/// The columns of `results.csv` that must not depend on interruptions (not the latency, not the
/// training wall time).
fn outcomes(dir: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(dir.join("results.csv")).unwrap();
    let header: Vec<&str> = text.lines().next().unwrap().split(',').collect();
    let timed = ["policy_ms_mean", "train_wall_s"].map(|c| {
        header
            .iter()
            .position(|h| *h == c)
            .unwrap_or_else(|| panic!("no column {c}"))
    });
    text.lines()
        .map(|l| {
            l.split(',')
                .enumerate()
                .filter(|(i, _)| !timed.contains(i))
                .map(|(_, f)| f)
                .collect::<Vec<_>>()
                .join(",")
        })
        .collect()
}

fn sweep(file: &Path, out: &Path) -> std::process::Output {
    Command::new(exe())
        .args([
            "sweep",
            file.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ])
        .output()
        .unwrap()
}

#[test]
fn a_tiny_sweep_runs_end_to_end_and_a_killed_one_resumes_to_the_same_results() {
    let d = tmp("e2e");
    let file = write_tiny(&d);
    let whole = d.join("whole");
    let o = sweep(&file, &whole);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report = std::fs::read_to_string(whole.join("report.md")).unwrap();
    assert!(
        report.contains("| iDP3 |") && report.contains("(21/38)"),
        "{report}"
    );
    assert!(
        report.contains("skipped (no pretrained weights: set IDP3_TEST_WEIGHTS_THAT_ARE_NOT_SET"),
        "{report}"
    );
    assert!(whole.join("charts/tiny.png").is_file());
    // The control rows stand above the methods, and they ran.
    let operator = report
        .find("| Operator (control) |")
        .expect("the operator row");
    let blind = report
        .find("| Blind Linear (control) |")
        .expect("the blind row");
    assert!(
        operator < blind && blind < report.find("| Linear |").unwrap(),
        "{report}"
    );
    let rows = outcomes(&whole);
    assert_eq!(rows.len(), 7, "{rows:?}");
    // Every row has the header's fields, the rounds-by-outcome columns included, and a finished
    // cell's outcomes add up to its rounds.
    let csv = std::fs::read_to_string(whole.join("results.csv")).unwrap();
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let ends = [
        "placed",
        "dropped",
        "knocked_over",
        "off_table",
        "completed",
        "timeout",
    ];
    assert!(header.ends_with(&ends), "{header:?}");
    let col = |n: &str| header.iter().position(|h| *h == n).unwrap();
    for line in csv.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        assert_eq!(f.len(), header.len(), "{line}");
        if f[col("status")] == "done" {
            let sum: u32 = ends.iter().map(|c| f[col(c)].parse::<u32>().unwrap()).sum();
            assert_eq!(sum.to_string(), f[col("rounds")], "{line}");
        }
    }
    assert_eq!(
        rows.iter().filter(|r| r.contains(",done,")).count(),
        5,
        "{rows:?}"
    );
    assert!(rows.iter().any(|r| r.contains(",operator,")), "{rows:?}");
    assert!(rows.iter().any(|r| r.contains(",blind,")), "{rows:?}");
    assert_eq!(rows.iter().filter(|r| r.contains(",skipped,")).count(), 1);
    // The three methods share one demonstration stage and train once each.
    assert_eq!(
        std::fs::read_dir(whole.join("cache/demos"))
            .unwrap()
            .count(),
        1
    );
    assert_eq!(
        std::fs::read_dir(whole.join("cache/train"))
            .unwrap()
            .count(),
        3
    );
    // Running it again does nothing and reports the same.
    let o = sweep(&file, &whole);
    assert!(o.status.success());
    assert_eq!(outcomes(&whole), rows);

    // Two workers share the demonstration stage through its lock and give the same results.
    let parallel = d.join("parallel");
    let o = Command::new(exe())
        .args(["sweep", file.to_str().unwrap(), "--jobs", "2", "--out"])
        .arg(&parallel)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(outcomes(&parallel), rows, "--jobs 2 differs");
    assert_eq!(
        std::fs::read_dir(parallel.join("cache/demos"))
            .unwrap()
            .count(),
        1
    );

    // Killed with SIGKILL while the first policy trains, then run again.
    let killed = d.join("killed");
    let mut child = Command::new(exe())
        .args([
            "sweep",
            file.to_str().unwrap(),
            "--out",
            killed.to_str().unwrap(),
        ])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    let train = killed.join("cache/train");
    loop {
        let started = std::fs::read_dir(&train)
            .map(|rd| {
                rd.flatten()
                    .any(|e| e.path().join("checkpoint/state.json").exists())
            })
            .unwrap_or(false);
        if started || t0.elapsed() > Duration::from_secs(300) {
            break;
        }
        if let Some(s) = child.try_wait().unwrap() {
            panic!("the sweep ended ({s}) before it could be killed");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    // It died inside a training stage: its lock is left behind, held by a dead process.
    let locks: Vec<PathBuf> = std::fs::read_dir(&train)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "lock"))
        .collect();
    assert_eq!(locks.len(), 1, "killed outside a training stage");
    let o = sweep(&file, &killed);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(outcomes(&killed), rows, "the resumed sweep differs");
    // The interrupted training resumed from its checkpoint rather than starting again.
    let done = std::fs::read_to_string(locks[0].with_extension("").join("DONE.json")).unwrap();
    let done: serde_json::Value = serde_json::from_str(&done).unwrap();
    assert!(done["resumed_from"].as_u64().unwrap() >= 2, "{done}");
    assert!(!locks[0].exists());
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn plans_are_deterministic_and_seeds_follow_the_cell_identity() {
    let a = tiny_plan();
    let b = tiny_plan();
    assert_eq!(
        serde_json::to_string(&a).unwrap(),
        serde_json::to_string(&b).unwrap()
    );
    // Four methods and the two default controls (operator, blind) in one setting.
    assert_eq!(a.cells.len(), 6);
    assert_eq!(
        a.rows,
        [
            "Operator (control)",
            "Blind Linear (control)",
            "Linear",
            "iDP3",
            "DP (R3M frozen)",
            "DP3"
        ]
    );
    assert_eq!(a.demos.len(), 1);
    assert!(
        a.demos[0].config.world_cloud_in_ego,
        "DP3 needs world-frame clouds"
    );
    assert_eq!(a.trains.len(), 3);
    // A new method in front and the settings reordered: every old cell keeps its id and seeds.
    let mut e = a.experiment.clone();
    let mut extra = e.methods[1].clone();
    extra.name = "iDP3 2048".into();
    extra.points = Some(2048);
    e.methods.insert(0, extra);
    let c = plan(&e, Profile::Cpu, Path::new("."), "x").unwrap();
    // (The blind row follows the first method, so it is a new row there.)
    for old in a.cells.iter().filter(|o| !o.method.starts_with("Blind")) {
        let new = c.cells.iter().find(|n| n.method == old.method).unwrap();
        assert_ne!(new.index, old.index);
        assert_eq!(new.id, old.id);
        assert_eq!(
            new.eval.as_ref().map(|e| e.seed),
            old.eval.as_ref().map(|e| e.seed)
        );
        assert_eq!(new.train_key, old.train_key);
    }
    let seeds: std::collections::BTreeSet<u64> = c.trains.iter().map(|t| t.train.seed).collect();
    assert_eq!(seeds.len(), c.trains.len(), "distinct work, distinct seeds");
    // The paper profile is a different plan with the same grid.
    let p = plan(&a.experiment, Profile::Paper, Path::new("."), "x").unwrap();
    assert_eq!(p.cells.len(), a.cells.len());
    assert_ne!(p.cells[0].id, a.cells[0].id);
    match &p.trains[0].policy {
        PolicyConfig::Idp3(c) => assert_eq!(c.encoder_hidden, 128),
        other => panic!("{other:?}"),
    }
}

/// One method, one setting: a learning curve over two checkpoints of one run, with a held-out
/// demonstration for the offline action error.
const CURVE: &str = r#"
name = "curve"
[profile.cpu]
demo_rounds = 1
demo_max_seconds = 40
heldout_demos = 1
heldout_samples = 3
train_steps = 8
checkpoint_steps = [4, 8]
batch_size = 4
eval_episodes = 1
eval_steps = 30
[profile.paper]
demo_rounds = 20
train_epochs = 300.0
batch_size = 64
eval_episodes = 3
eval_steps = 1000

[[method]]
name = "iDP3"
policy = "idp3"
points = 256

[[setting]]
name = "1st-1"
task = "pick_place"
view = "ego"
demos = 1
"#;

#[test]
fn a_learning_curve_evaluates_each_checkpoint_with_its_budget_and_offline_error() {
    let d = tmp("curve");
    let file = d.join("curve.toml");
    std::fs::write(&file, CURVE).unwrap();
    let e = Experiment::parse(CURVE, "curve.toml", Path::new(".")).unwrap();
    let pl = plan(&e, Profile::Cpu, Path::new("."), "curve.toml").unwrap();
    assert_eq!(
        pl.rows,
        [
            "Operator (control)",
            "Blind iDP3 (control)",
            "iDP3 @ 4 steps",
            "iDP3 @ 8 steps"
        ]
    );
    assert_eq!(pl.trains.len(), 1, "one run gives both points");
    assert_eq!(pl.trains[0].train.keep_steps, [4, 8]);
    // The blind row evaluates the last checkpoint.
    let blind = pl
        .cells
        .iter()
        .find(|c| c.method.starts_with("Blind"))
        .unwrap();
    assert_eq!(blind.train_step, Some(8));
    // An epoch-based length trains twice the steps on twice the frames.
    let paper = plan(&e, Profile::Paper, Path::new("."), "curve.toml").unwrap();
    let t = &paper.trains[0];
    assert_eq!(t.resolved(6400).steps, 30_000);
    assert_eq!(t.resolved(12_800).steps, 60_000);
    assert_eq!(t.resolved(12_800).warmup_steps, 500);
    assert!((t.epochs_of(30_000, 6400) - 300.0).abs() < 1e-9);

    let out = d.join("out");
    let o = sweep(&file, &out);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    for needle in [
        "| iDP3 @ 4 steps |",
        "| iDP3 @ 8 steps |",
        "## Training budget and offline action error",
        "## Learning curve",
    ] {
        assert!(report.contains(needle), "{needle} not in {report}");
    }
    assert!(out.join("charts/success_by_samples.png").is_file());
    assert!(
        out.join("charts/curve.png").is_file(),
        "the table's own chart is kept"
    );
    let csv = std::fs::read_to_string(out.join("results.csv")).unwrap();
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let rows: Vec<Vec<&str>> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    let policy_rows: Vec<&Vec<&str>> = rows.iter().filter(|r| r[3] == "policy").collect();
    assert_eq!(policy_rows.len(), 2);
    for (r, (steps, samples)) in policy_rows.iter().zip([("4", "16"), ("8", "32")]) {
        assert_eq!(r[col("train_steps")], steps);
        assert_eq!(r[col("train_samples")], samples);
        let rmse: f64 = r[col("heldout_action_rmse")].parse().unwrap();
        let hold: f64 = r[col("heldout_hold_rmse")].parse().unwrap();
        assert!(rmse.is_finite() && rmse > 0.0 && hold.is_finite(), "{r:?}");
        assert!(r[col("train_epochs")].parse::<f64>().unwrap() > 0.0);
    }
    // The snapshots exist and the metrics hold one offline line per checkpoint.
    let train = std::fs::read_dir(out.join("cache/train"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .find(|p| p.is_dir())
        .unwrap();
    for step in [4, 8] {
        assert!(idp3::policy::TrainConfig::snapshot_dir(&train, step)
            .join("model.mpk")
            .exists());
    }
    let metrics = std::fs::read_to_string(train.join("metrics.jsonl")).unwrap();
    assert_eq!(
        metrics.matches("heldout_action_rmse").count(),
        2,
        "{metrics}"
    );
    // Two demonstrations were recorded: one trains, one is held out.
    let demos = std::fs::read_dir(out.join("cache/demos"))
        .unwrap()
        .flatten()
        .find(|e| e.path().is_dir())
        .unwrap()
        .path()
        .join("demos");
    assert!(demos.join("demo_0001.mcap").exists());
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn plan_run_cell_and_collect_work_as_array_tasks() {
    let d = tmp("array");
    let file = write_tiny(&d);
    let out = d.join("sweep");
    let o = Command::new(exe())
        .args([
            "sweep",
            "plan",
            file.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("6 cells"));
    let first = std::fs::read(out.join("plan.json")).unwrap();
    // Planning again into the same directory is a no-op; a different grid is refused.
    let o = Command::new(exe())
        .args([
            "sweep",
            "plan",
            file.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(o.status.success());
    assert_eq!(std::fs::read(out.join("plan.json")).unwrap(), first);
    let other = d.join("other.toml");
    std::fs::write(&other, TINY.replace("eval_steps = 45", "eval_steps = 46")).unwrap();
    let o = Command::new(exe())
        .args([
            "sweep",
            "plan",
            other.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("different plan"));
    assert_eq!(
        std::fs::read_to_string(out.join("cells.jsonl"))
            .unwrap()
            .lines()
            .count(),
        6
    );

    // Cell 2 (the skipped image baseline) from the Slurm variable: done at once.
    let o = Command::new(exe())
        .args(["sweep", "run-cell", out.to_str().unwrap()])
        .env("SLURM_ARRAY_TASK_ID", "2")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(r["index"], 2);
    assert!(r["skipped"]
        .as_str()
        .unwrap()
        .contains("no pretrained weights"));
    for (env, value, needle) in [
        (None, "", "no cell index"),
        (
            Some("SLURM_ARRAY_TASK_ID"),
            "x1",
            "'x1' is not a cell index",
        ),
        (
            Some("SLURM_ARRAY_TASK_ID"),
            "6",
            "out of range: the plan has 6 cells",
        ),
    ] {
        let mut cmd = Command::new(exe());
        cmd.args(["sweep", "run-cell", out.to_str().unwrap()])
            .env_remove("SLURM_ARRAY_TASK_ID")
            .env_remove("JOB_COMPLETION_INDEX")
            .env_remove("AWS_BATCH_JOB_ARRAY_INDEX")
            .env_remove("BATCH_TASK_INDEX");
        if let Some(k) = env {
            cmd.env(k, value);
        }
        let o = cmd.output().unwrap();
        assert!(!o.status.success());
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(needle), "{err}");
    }
    // Collect lists what has not finished.
    let o = Command::new(exe())
        .args(["sweep", "collect", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(report.contains("Not finished (5 cells)"), "{report}");
    assert!(report.contains("1 of 6 cells finished"), "{report}");
    // The sbatch file covers the array.
    let o = Command::new(exe())
        .args([
            "sweep",
            "slurm-script",
            out.to_str().unwrap(),
            "--concurrency",
            "2",
            "--partition",
            "gpu",
        ])
        .output()
        .unwrap();
    assert!(o.status.success());
    let s = std::fs::read_to_string(out.join("sweep.sbatch")).unwrap();
    assert!(s.contains("#SBATCH --array=0-5%2"), "{s}");
    assert!(s.contains("#SBATCH --partition=gpu"));
    assert!(s.contains("sweep run-cell"));
    assert!(
        s.contains(" --device cpu\n"),
        "no GPUs asked for: the CPU; {s}"
    );
    assert!(out.join("logs").is_dir());
    // Asking Slurm for GPUs makes the tasks train and evaluate on them.
    let o = Command::new(exe())
        .args([
            "sweep",
            "slurm-script",
            out.to_str().unwrap(),
            "--gpus",
            "1",
        ])
        .output()
        .unwrap();
    assert!(o.status.success());
    let s = std::fs::read_to_string(out.join("sweep.sbatch")).unwrap();
    assert!(
        s.contains("#SBATCH --gpus=1") && s.contains(" --device cuda\n"),
        "{s}"
    );
    if !cfg!(feature = "cuda") {
        // A device this build lacks is refused before any work, naming the feature.
        let o = Command::new(exe())
            .args(["sweep", "run-cell", out.to_str().unwrap(), "--index", "1"])
            .args(["--device", "cuda"])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && err.contains("--features cuda"),
            "{err}"
        );
    }
    let _ = std::fs::remove_dir_all(&d);
}

fn parse_err(text: &str) -> String {
    Experiment::parse(text, "bad.toml", Path::new("."))
        .unwrap_err()
        .to_string()
}

#[test]
fn malformed_experiment_files_name_the_field_and_value() {
    for (from, to, needles) in [
        (
            "title = \"Tiny\"",
            "title = \"Tiny\"\ntitel = 1",
            vec!["bad.toml", "titel"],
        ),
        (
            "horizon = 8",
            "horizon = 6",
            vec!["method[0].horizon", "6", "divisible by 4"],
        ),
        (
            "name = \"iDP3\"",
            "name = \"Linear\"",
            vec!["method[1].name", "'Linear'", "unique"],
        ),
        (
            "name = \"iDP3\"",
            "name = \"Operator (control)\"",
            vec!["method[1].name", "control row"],
        ),
        (
            "title = \"Tiny\"",
            "title = \"Tiny\"\ncontrols = [\"operator\", \"operator\"]",
            vec!["controls[1]", "once"],
        ),
        (
            "title = \"Tiny\"",
            "title = \"Tiny\"\ncontrols = [\"teacher\"]",
            vec!["bad.toml", "teacher"],
        ),
        (
            "demos = 1",
            "demos = 0",
            vec!["setting[0].demos", "at least 1"],
        ),
        (
            "demos = 1",
            "demos = 1\ndemo_max_seconds = -5",
            vec!["setting[0].demo_max_seconds", "-5", "positive"],
        ),
        (
            "view = \"ego\"",
            "view = \"ego\"\nscene = \"garage\"",
            vec!["setting[0].scene", "'garage'", "kitchen"],
        ),
        (
            "\"1st-1\" = \"21/38\"",
            "\"1st-2\" = \"21/38\"",
            vec!["method[1].paper", "'1st-2'", "no setting"],
        ),
        (
            "train_steps = 8",
            "train_steps = 0",
            vec!["profile.cpu.train_steps", "at least 1"],
        ),
        (
            "train_steps = 8",
            "train_steps = 8\ntrain_epochs = 2.0",
            vec!["profile.cpu.train_steps", "at most one"],
        ),
        (
            "train_steps = 8",
            "train_epochs = -1.0",
            vec!["profile.cpu.train_epochs", "-1"],
        ),
        (
            "train_steps = 8",
            "train_steps = 8\ncheckpoint_steps = [4, 9]",
            vec![
                "profile.cpu.checkpoint_steps",
                "[4, 9]",
                "at most train_steps = 8",
            ],
        ),
        (
            "train_steps = 8",
            "train_epochs = 3.0\ncheckpoint_steps = [4]",
            vec!["profile.cpu.checkpoint_steps", "needs `train_steps`"],
        ),
        (
            "policy = \"dp\"",
            "policy = \"dpp\"",
            vec!["bad.toml", "dpp"],
        ),
        (
            "task = \"pick_place\"",
            "task = \"stack\"",
            vec!["bad.toml", "stack"],
        ),
        (
            "points = 256\nhorizon",
            "points = 20000\nhorizon",
            vec!["method[0].points", "20000"],
        ),
        (
            "mode = \"frozen\" }",
            "mode = \"frozen\", path = \"w.safetensors\" }",
            vec!["method[2].pretrained", "exactly one"],
        ),
    ] {
        assert!(TINY.contains(from), "{from}");
        let msg = parse_err(&TINY.replacen(from, to, 1));
        for n in needles {
            assert!(msg.contains(n), "'{n}' not in: {msg}");
        }
    }
    let msg = Experiment::load(Path::new("/nonexistent/x.toml"))
        .unwrap_err()
        .to_string();
    assert!(msg.contains("/nonexistent/x.toml"), "{msg}");
}

#[test]
fn shipped_experiments_parse_and_plan() {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/experiments");
    let mut n = 0;
    for entry in std::fs::read_dir(dir).unwrap() {
        let p = entry.unwrap().path();
        if p.extension().is_some_and(|e| e == "toml") {
            let (e, base) = Experiment::load(&p).unwrap_or_else(|e| panic!("{e}"));
            for profile in [Profile::Cpu, Profile::Paper] {
                let pl = plan(&e, profile, &base, &p.display().to_string()).unwrap();
                assert!(!pl.cells.is_empty());
            }
            n += 1;
        }
    }
    assert!(n >= 5, "{n} experiment files");
    assert_eq!(Experiment::quick().name, "quick");
    // The paper profile of the baselines trains each method by its reference recipe: its batch,
    // its epochs over the setting's frames (twice the steps for twice the frames).
    let p = Path::new(dir).join("baselines.toml");
    let (e, base) = Experiment::load(&p).unwrap();
    let pl = plan(&e, Profile::Paper, &base, "baselines.toml").unwrap();
    for t in &pl.trains {
        let (batch, epochs) = match t.policy {
            PolicyConfig::Idp3(_) => (64, 301.0),
            PolicyConfig::Dp3(_) => (128, 3000.0),
            PolicyConfig::Dp(_) => (32, 301.0),
        };
        assert_eq!(t.train.batch_size, batch);
        assert_eq!(t.epochs.as_ref().map(|e| e.epochs), Some(epochs));
        let one = t.resolved(4000).steps;
        assert_eq!(one, (epochs * 4000.0 / batch as f64).ceil() as usize);
        assert!(t.resolved(8000).steps >= 2 * one - 1);
    }
    assert!(pl.demos.iter().all(|d| d.heldout == 1));
}

#[test]
fn a_setting_can_give_its_demonstrations_more_time_without_moving_other_cells() {
    let base = tiny_plan();
    let longer = TINY.replace("demos = 1\n", "demos = 1\ndemo_max_seconds = 90\n");
    let e = Experiment::parse(&longer, "tiny.toml", Path::new(".")).unwrap();
    let pl = plan(&e, Profile::Cpu, Path::new("."), "tiny.toml").unwrap();
    assert_eq!(
        base.demos[0].config.max_seconds, 40.0,
        "the profile's limit"
    );
    assert_eq!(pl.demos[0].config.max_seconds, 90.0, "the setting's own");
    assert_ne!(base.demos[0].key, pl.demos[0].key);
    // Unset, the field leaves the stage keys as they were: the capability table's Pick&Place
    // cells keep the identities of the cells committed before it existed (results/points holds
    // the same iDP3 cell under this id).
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("experiments/capability.toml");
    let (e, dir) = Experiment::load(&p).unwrap();
    let pl = plan(&e, Profile::Cpu, &dir, "capability.toml").unwrap();
    assert!(
        pl.cells[0].id.starts_with("f3a405e443c3"),
        "{}",
        pl.cells[0].id
    );
    for d in &pl.demos {
        let want = if d.task != idp3::sim::task::TaskKind::PickPlace {
            1200.0
        } else {
            600.0
        };
        assert_eq!(d.config.max_seconds, want, "{:?}", d.task);
    }
}

#[test]
fn confidence_intervals_and_paper_numbers() {
    assert_eq!(t95(1), 12.706);
    assert_eq!(t95(100), 1.96);
    let (m, ci) = mean_ci95(&[0.5]);
    assert_eq!((m, ci), (0.5, None));
    let (m, ci) = mean_ci95(&[0.4, 0.6]);
    assert!((m - 0.5).abs() < 1e-12);
    let (lo, hi) = ci.unwrap();
    // s = 0.1414, half-width = 12.706 * 0.1414 / sqrt(2) = 1.2706
    assert!((hi - lo - 2.0 * 1.2706).abs() < 1e-3, "{lo} {hi}");
    assert_eq!(paper_rate("21/38"), Some(21.0 / 38.0));
    assert_eq!(paper_rate("0/0"), Some(0.0));
    assert_eq!(paper_rate("--"), None);
}
