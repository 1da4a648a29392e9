//! Collecting finished cells into the paper's tables: `report.md` (ours beside the paper's numbers),
//! `results.csv` (one row per cell), `results.json` and one PNG chart per table.
//!
//! Pick&Place cells report successful grasps over grasp attempts ("21/38"), summed over episodes
//! and replicates, as the paper does; Pour and Wipe report the mean round score. With more than
//! one replicate, each group also gets the mean of the per-replicate success rates and its 95%
//! confidence interval (Student's t).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Serialize;

use super::plan::Plan;
use super::run::{CellResult, SweepDirs};
use super::ExperimentError;
use crate::sim::task::{OutcomeCounts, TaskKind};
use crate::util::chart::{bar_chart, Bar, BarGroup};

/// A (method, setting) entry of a table, aggregated over replicates.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Entry {
    pub method: String,
    pub setting: String,
    pub group: String,
    pub task: TaskKind,
    /// Finished replicates / planned ones.
    pub finished: usize,
    pub planned: usize,
    pub successes: u32,
    pub attempts: u32,
    /// Attempts cut off by an episode's end (not in `attempts`).
    pub unresolved_attempts: u32,
    pub rounds: u32,
    /// Rounds with a lift, and rounds by outcome, over the finished replicates (zero for cells
    /// evaluated before outcomes were counted).
    pub lifts: u32,
    pub outcomes: OutcomeCounts,
    /// Mean over replicates of the success rate (Pick&Place: successes / attempts; else score).
    pub rate_mean: f64,
    /// 95% confidence interval of `rate_mean`, with two or more replicates.
    pub rate_ci95: Option<(f64, f64)>,
    /// The pooled result: successes / attempts (Pick&Place) or the mean round score, over every
    /// episode and replicate.
    pub pooled_rate: f64,
    /// Its 95% interval: Wilson's for Pick&Place, Student's t over rounds for a mean score.
    pub interval95: Option<(f64, f64)>,
    /// Evaluation episodes behind the entry (rounds / episodes: how many rounds each held).
    pub episodes: usize,
    /// Whether the row is a control (operator, blind, replay) rather than a method.
    pub control: bool,
    pub policy_ms_mean: f64,
    /// The paper's number for this entry, as printed there.
    pub paper: Option<String>,
    /// Why it did not run, when skipped.
    pub skipped: Option<String>,
    /// The evaluated policies' training, mean over the finished replicates (none for the
    /// operator and replay rows): steps, samples, epochs, wall time, offline action error.
    pub train_steps: Option<f64>,
    pub train_samples: Option<f64>,
    pub train_epochs: Option<f64>,
    pub train_wall_s: Option<f64>,
    pub heldout_action_rmse: Option<f64>,
    pub heldout_hold_rmse: Option<f64>,
}

/// The mean of the values present (`None` when none is).
fn mean_of(values: impl Iterator<Item = Option<f64>>) -> Option<f64> {
    let v: Vec<f64> = values.flatten().collect();
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

impl Entry {
    /// The entry as the paper prints it: "s/a" for Pick&Place, the score otherwise.
    pub fn display(&self) -> String {
        if let Some(why) = &self.skipped {
            return format!("skipped ({why})");
        }
        if self.finished == 0 {
            return "not run".into();
        }
        let main = match self.task {
            TaskKind::PickPlace => format!("{}/{}", self.successes, self.attempts),
            _ => format!("{:.2}", self.pooled_rate),
        };
        match self.interval95 {
            Some((lo, hi)) => format!("{main} [{lo:.2}, {hi:.2}]"),
            None => main,
        }
    }
}

/// What `collect` found.
#[derive(Clone, Debug, Serialize)]
pub struct Collected {
    pub experiment: String,
    pub title: String,
    pub profile: String,
    pub cells_planned: usize,
    pub cells_finished: usize,
    pub entries: Vec<Entry>,
    pub cells: Vec<CellResult>,
    /// Cells without a result: (index, method, setting, replicate).
    pub missing: Vec<(usize, String, String, u32)>,
}

use crate::util::stats::RoundScores;
pub use crate::util::stats::{mean_ci95, t95, wilson95};

/// A paper number ("21/38", "9/10", "0/0", "0.85") as a rate.
pub fn paper_rate(s: &str) -> Option<f64> {
    match s.split_once('/') {
        Some((a, b)) => {
            let (a, b): (f64, f64) = (a.trim().parse().ok()?, b.trim().parse().ok()?);
            Some(if b > 0.0 { a / b } else { 0.0 })
        }
        None => s.trim().parse().ok(),
    }
}

/// The tables' rows in report order: the controls, then the methods (plans written before the
/// control rows existed list no rows: their methods).
fn rows(plan: &Plan) -> Vec<String> {
    if plan.rows.is_empty() {
        plan.experiment
            .methods
            .iter()
            .map(|m| m.name.clone())
            .collect()
    } else {
        plan.rows.clone()
    }
}

/// Reads every finished cell of a sweep and aggregates the tables.
pub fn collect(plan: &Plan, dirs: &SweepDirs) -> Result<Collected, ExperimentError> {
    let mut cells = Vec::new();
    let mut missing = Vec::new();
    for c in &plan.cells {
        let path = dirs.cell(c).join(SweepDirs::RESULT);
        match std::fs::read_to_string(&path) {
            Ok(text) => cells.push(
                serde_json::from_str::<CellResult>(&text)
                    .map_err(|e| ExperimentError::file(&path, e))?,
            ),
            Err(_) => missing.push((c.index, c.method.clone(), c.setting.clone(), c.replicate)),
        }
    }
    let mut entries = Vec::new();
    for row in rows(plan) {
        let paper = plan.experiment.methods.iter().find(|m| m.name == row);
        let control = plan
            .cells
            .iter()
            .any(|c| c.method == row && c.controller != super::plan::CellController::Policy);
        for s in &plan.experiment.settings {
            let planned = plan
                .cells
                .iter()
                .filter(|c| c.method == row && c.setting == s.name)
                .count();
            let done: Vec<&CellResult> = cells
                .iter()
                .filter(|c| c.method == row && c.setting == s.name)
                .collect();
            let ran: Vec<&&CellResult> = done.iter().filter(|c| c.skipped.is_none()).collect();
            let rates: Vec<f64> = ran.iter().map(|c| c.success_rate).collect();
            let (rate_mean, rate_ci95) = mean_ci95(&rates);
            let calls: f64 = ran.len().max(1) as f64;
            let (successes, attempts) = (
                ran.iter().map(|c| c.successes).sum::<u32>(),
                ran.iter().map(|c| c.attempts).sum::<u32>(),
            );
            let mut scores = RoundScores::default();
            for c in &ran {
                scores.merge(&RoundScores {
                    rounds: c.rounds,
                    sum: c.mean_score * c.rounds as f64,
                    sum_sq: c.score_sq_sum,
                });
            }
            let (pooled_rate, interval95) = match s.task {
                TaskKind::PickPlace => (
                    successes as f64 / attempts.max(1) as f64,
                    wilson95(successes, attempts),
                ),
                _ => (scores.mean(), scores.ci95()),
            };
            entries.push(Entry {
                method: row.clone(),
                setting: s.name.clone(),
                group: s.group.clone(),
                task: s.task,
                finished: ran.len(),
                planned,
                successes,
                attempts,
                unresolved_attempts: ran.iter().map(|c| c.unresolved_attempts).sum(),
                rounds: ran.iter().map(|c| c.rounds).sum(),
                lifts: ran.iter().map(|c| c.lifts).sum(),
                outcomes: ran.iter().fold(OutcomeCounts::default(), |mut o, c| {
                    o.merge(&c.outcomes);
                    o
                }),
                rate_mean,
                rate_ci95,
                pooled_rate,
                interval95,
                episodes: ran.iter().map(|c| c.episodes).sum(),
                control,
                policy_ms_mean: ran.iter().map(|c| c.policy_ms_mean).sum::<f64>() / calls,
                paper: paper.and_then(|m| m.paper.get(&s.name).cloned()),
                skipped: done.iter().find_map(|c| c.skipped.clone()),
                train_steps: mean_of(ran.iter().map(|c| c.train_steps.map(|v| v as f64))),
                train_samples: mean_of(ran.iter().map(|c| c.train_samples.map(|v| v as f64))),
                train_epochs: mean_of(ran.iter().map(|c| c.train_epochs)),
                train_wall_s: mean_of(ran.iter().map(|c| c.train_wall_s)),
                heldout_action_rmse: mean_of(ran.iter().map(|c| c.heldout_action_rmse)),
                heldout_hold_rmse: mean_of(ran.iter().map(|c| c.heldout_hold_rmse)),
            });
        }
    }
    Ok(Collected {
        experiment: plan.experiment.name.clone(),
        title: plan.experiment.title.clone(),
        profile: plan.profile.name().into(),
        cells_planned: plan.cells.len(),
        cells_finished: cells.len(),
        entries,
        cells,
        missing,
    })
}

fn slug(s: &str) -> String {
    let s: String = s
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() {
                c.to_ascii_lowercase()
            } else {
                '_'
            }
        })
        .collect();
    if s.is_empty() {
        "results".into()
    } else {
        s
    }
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// Writes `report.md`, `results.csv`, `results.json` and `charts/*.png` into the sweep directory;
/// returns the paths written.
pub fn write_report(
    plan: &Plan,
    dirs: &SweepDirs,
    c: &Collected,
) -> Result<Vec<PathBuf>, ExperimentError> {
    let root = &dirs.root;
    let mut written = Vec::new();
    let mut groups: Vec<String> = Vec::new();
    for s in &plan.experiment.settings {
        if !groups.contains(&s.group) {
            groups.push(s.group.clone());
        }
    }
    let title = if c.title.is_empty() {
        c.experiment.clone()
    } else {
        c.title.clone()
    };
    let mut md = format!(
        "# {title}\n\n{}\n\nExperiment `{}` ({}), profile `{}`, idp3 {}: {} of {} cells finished. \
         Each entry is ours, then the paper's number in parentheses. Pick&Place: successful grasps / \
         grasp attempts, summed over episodes and replicates; Pour and Wipe: the mean round score \
         (the fraction of particles poured, of dirt wiped). Square brackets: the 95% interval \
         (Wilson's for successes / attempts, Student's t over rounds for a score). The rows marked \
         (control) calibrate the table: the scripted operator through the same evaluation (what a \
         competent controller gets) and the first method with its camera frozen at the first frame \
         of a decoy episode, the same scene with its objects placed independently (what the task \
         gives away without vision).\n",
        plan.experiment.description.trim(),
        c.experiment,
        plan.source,
        c.profile,
        plan.version,
        c.cells_finished,
        c.cells_planned
    );
    let charts = root.join("charts");
    for g in &groups {
        let settings: Vec<&super::SettingSpec> = plan
            .experiment
            .settings
            .iter()
            .filter(|s| &s.group == g)
            .collect();
        let all_pick = settings.iter().all(|s| s.task == TaskKind::PickPlace);
        md.push_str(&format!(
            "\n## {}\n\n| Method |",
            if g.is_empty() { "Results" } else { g }
        ));
        for s in &settings {
            md.push_str(&format!(" {} |", s.name));
        }
        if all_pick {
            md.push_str(" Total |");
        }
        md.push_str("\n|---|");
        md.push_str(&"---|".repeat(settings.len() + all_pick as usize));
        md.push('\n');
        let mut chart_groups: Vec<(String, Vec<Option<Bar>>)> = settings
            .iter()
            .map(|s| (s.name.clone(), Vec::new()))
            .collect();
        let row_names = rows(plan);
        for m in &row_names {
            md.push_str(&format!("| {m} |"));
            let (mut ts, mut ta, mut ps, mut pa, mut paper_total) = (0u32, 0u32, 0.0, 0.0, true);
            for (k, s) in settings.iter().enumerate() {
                let e = c
                    .entries
                    .iter()
                    .find(|e| &e.method == m && e.setting == s.name)
                    .expect("an entry per method and setting");
                let paper = e
                    .paper
                    .as_deref()
                    .map(|p| format!(" ({p})"))
                    .unwrap_or_default();
                md.push_str(&format!(" {}{paper} |", e.display()));
                ts += e.successes;
                ta += e.attempts;
                match e.paper.as_deref().and_then(|p| p.split_once('/')) {
                    Some((a, b)) => match (a.trim().parse::<f64>(), b.trim().parse::<f64>()) {
                        (Ok(a), Ok(b)) => {
                            ps += a;
                            pa += b;
                        }
                        _ => paper_total = false,
                    },
                    None => paper_total = false,
                }
                chart_groups[k].1.push((e.finished > 0).then(|| Bar {
                    value: e.pooled_rate,
                    interval: e.interval95,
                    reference: e.paper.as_deref().and_then(paper_rate),
                }));
            }
            if all_pick {
                let paper = if paper_total {
                    format!(" ({ps:.0}/{pa:.0})")
                } else {
                    String::new()
                };
                let wilson = wilson95(ts, ta)
                    .map(|(lo, hi)| format!(" [{lo:.2}, {hi:.2}]"))
                    .unwrap_or_default();
                md.push_str(&format!(" {ts}/{ta}{wilson}{paper} |"));
            }
            md.push('\n');
        }
        let file = format!("{}.png", slug(if g.is_empty() { &c.experiment } else { g }));
        let groups_ref: Vec<BarGroup<'_>> = chart_groups
            .iter()
            .map(|(label, bars)| BarGroup {
                label,
                bars: bars.clone(),
            })
            .collect();
        let legend: Vec<&str> = row_names.iter().map(String::as_str).collect();
        let (w, h) = (900u32, 460u32);
        let img = bar_chart(
            w,
            h,
            &format!(
                "{} success rate (black: paper)",
                if g.is_empty() { &title } else { g }
            ),
            &groups_ref,
            &legend,
            1.0,
        )
        .map_err(|e| ExperimentError::file(&charts.join(&file), e))?;
        let path = charts.join(&file);
        std::fs::create_dir_all(&charts).map_err(|e| ExperimentError::file(&charts, e))?;
        crate::sensor::output::write_rgb_png(&path, w, h, &img)
            .map_err(|e| ExperimentError::file(&path, e))?;
        md.push_str(&format!(
            "\n![{}](charts/{file})\n",
            if g.is_empty() { "results" } else { g }
        ));
        written.push(path);
    }
    let trained: Vec<&Entry> = c
        .entries
        .iter()
        .filter(|e| e.finished > 0 && e.train_steps.is_some())
        .collect();
    if !trained.is_empty() {
        md.push_str(
            "\n## Training budget and offline action error\n\nPer row and setting, the mean over \
             finished replicates: optimizer steps, samples (steps x batch), epochs over the \
             setting's training frames, training wall time, and the action error (RMSE, rad) on \
             held-out demonstrations beside what holding still scores there, both over the \
             method's own prediction horizon (iDP3 and DP 16 actions, DP3 4: the hold-still figure \
             grows with the horizon, so compare a row's error with its own).\n\n\
             | Row | Setting | steps | samples | epochs | training wall time | held-out action RMSE | hold-still RMSE |\n\
             |---|---|---|---|---|---|---|---|\n",
        );
        let opt = |v: Option<f64>, f: &dyn Fn(f64) -> String| v.map_or("-".into(), f);
        for e in &trained {
            md.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} | {} | {} |\n",
                e.method,
                e.setting,
                opt(e.train_steps, &|v| format!("{v:.0}")),
                opt(e.train_samples, &|v| format!("{v:.0}")),
                opt(e.train_epochs, &|v| format!("{v:.1}")),
                opt(e.train_wall_s, &|v| format!("{:.1} min", v / 60.0)),
                opt(e.heldout_action_rmse, &|v| format!("{v:.4}")),
                opt(e.heldout_hold_rmse, &|v| format!("{v:.4}")),
            ));
        }
    }
    if plan.cells.iter().any(|cell| cell.train_step.is_some()) {
        let path = charts.join("success_by_samples.png");
        std::fs::create_dir_all(&charts).map_err(|e| ExperimentError::file(&charts, e))?;
        learning_curve_chart(plan, c, &path)?;
        md.push_str(
            "\n## Learning curve\n\nSuccess rate against training samples, per setting and \
             method: the pooled rate with its 95% interval (light lines), the operator (green) \
             and blind (grey) controls as horizontal lines.\n\n![learning curve](charts/success_by_samples.png)\n",
        );
        written.push(path);
    }
    let timing: Vec<&Entry> = c.entries.iter().filter(|e| e.finished > 0).collect();
    if !timing.is_empty() {
        md.push_str(
            "\n## Protocol and policy latency\n\nAn attempt still under way when its episode ends has no outcome: it is left out of \
             the attempts above and counted here (at most one per episode).\n\n\
             | Row | Setting | episodes | rounds per episode | attempts cut off by the episode's end | ms per action chunk |\n|---|---|---|---|---|---|\n",
        );
        for e in timing {
            md.push_str(&format!(
                "| {} | {} | {} | {:.1} | {} | {:.1} |\n",
                e.method,
                e.setting,
                e.episodes,
                e.rounds as f64 / e.episodes.max(1) as f64,
                e.unresolved_attempts,
                e.policy_ms_mean
            ));
        }
    }
    let ended: Vec<&Entry> = c
        .entries
        .iter()
        .filter(|e| e.finished > 0 && e.outcomes.total() > 0)
        .collect();
    if !ended.is_empty() {
        md.push_str(
            "\n## How the rounds ended\n\nWhere a row fails: rounds in which the object was \
             lifted (the rounds the episodes' ends interrupt included, so it can exceed the \
             rounds), and every finished round by outcome (Pick&Place succeeds when the cup is \
             placed; a round that never gets there times out). Cells evaluated before outcomes \
             were counted are not in this table.\n\n\
             | Row | Setting | rounds | lifted | placed | dropped | knocked over | off the table | completed | timed out |\n\
             |---|---|---|---|---|---|---|---|---|---|\n",
        );
        for e in ended {
            let o = &e.outcomes;
            md.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
                e.method,
                e.setting,
                o.total(),
                e.lifts,
                o.placed,
                o.dropped,
                o.knocked_over,
                o.off_table,
                o.completed,
                o.timeout
            ));
        }
    }
    if !c.missing.is_empty() {
        md.push_str(&format!(
            "\n## Not finished ({} cells)\n\nRun them with `idp3 sweep run-cell {} --index I` \
             (or the sweep again: finished cells are skipped).\n\n",
            c.missing.len(),
            root.display()
        ));
        for (i, m, s, r) in &c.missing {
            md.push_str(&format!("- cell {i}: {m} / {s}, replicate {r}\n"));
        }
    }
    let report = root.join("report.md");
    crate::util::write_atomic(&report, md.as_bytes())
        .map_err(|e| ExperimentError::file(&report, e))?;
    written.push(report);

    let mut csv = String::from(
        "index,id,method,controller,setting,group,task,replicate,status,successes,attempts,rounds,episodes,success_rate,ci95_low,ci95_high,mean_score,policy_ms_mean,train_seed,eval_seed,train_steps,train_samples,train_epochs,train_wall_s,heldout_action_rmse,heldout_hold_rmse,lifts,placed,dropped,knocked_over,off_table,completed,timeout\n",
    );
    let by_index: BTreeMap<usize, &CellResult> = c.cells.iter().map(|r| (r.index, r)).collect();
    for cell in &plan.cells {
        let r = by_index.get(&cell.index);
        let status = match r {
            None => "missing",
            Some(r) if r.skipped.is_some() => "skipped",
            Some(_) => "done",
        };
        let num = |f: &dyn Fn(&CellResult) -> String| r.map(|r| f(r)).unwrap_or_default();
        csv.push_str(&format!(
            "{},{},{},{},{},{},{},{},{status},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
            cell.index,
            cell.id,
            csv_field(&cell.method),
            format!("{:?}", cell.controller).to_lowercase(),
            csv_field(&cell.setting),
            csv_field(&cell.group),
            cell.task.name(),
            cell.replicate,
            num(&|r| r.successes.to_string()),
            num(&|r| r.attempts.to_string()),
            num(&|r| r.rounds.to_string()),
            num(&|r| r.episodes.to_string()),
            num(&|r| format!("{:.6}", r.success_rate)),
            num(&|r| r
                .interval95
                .map_or(String::new(), |(lo, _)| format!("{lo:.6}"))),
            num(&|r| r
                .interval95
                .map_or(String::new(), |(_, hi)| format!("{hi:.6}"))),
            num(&|r| format!("{:.6}", r.mean_score)),
            num(&|r| format!("{:.3}", r.policy_ms_mean)),
            num(&|r| r.train_seed.to_string()),
            num(&|r| r.eval_seed.to_string()),
            num(&|r| r.train_steps.map_or(String::new(), |v| v.to_string())),
            num(&|r| r.train_samples.map_or(String::new(), |v| v.to_string())),
            num(&|r| r.train_epochs.map_or(String::new(), |v| format!("{v:.3}"))),
            num(&|r| r.train_wall_s.map_or(String::new(), |v| format!("{v:.1}"))),
            num(&|r| r
                .heldout_action_rmse
                .map_or(String::new(), |v| format!("{v:.6}"))),
            num(&|r| r
                .heldout_hold_rmse
                .map_or(String::new(), |v| format!("{v:.6}"))),
            r.map_or_else(|| ",,,,,,".to_string(), |r| outcome_fields(r)),
        ));
    }
    let csv_path = root.join("results.csv");
    crate::util::write_atomic(&csv_path, csv.as_bytes())
        .map_err(|e| ExperimentError::file(&csv_path, e))?;
    written.push(csv_path);
    let json_path = root.join("results.json");
    let json = serde_json::to_vec_pretty(c).map_err(|e| ExperimentError::file(&json_path, e))?;
    crate::util::write_atomic(&json_path, &json)
        .map_err(|e| ExperimentError::file(&json_path, e))?;
    written.push(json_path);
    Ok(written)
}

/// A cell's lifts and rounds by outcome as seven CSV fields; empty for a cell evaluated before
/// outcomes were counted (rounds, but none with an outcome), so that no reader takes them for 0.
fn outcome_fields(r: &CellResult) -> String {
    let o = &r.outcomes;
    if r.rounds > 0 && o.total() == 0 {
        return ",,,,,,".into();
    }
    format!(
        "{},{},{},{},{},{},{}",
        r.lifts, o.placed, o.dropped, o.knocked_over, o.off_table, o.completed, o.timeout
    )
}

/// Draws the learning curve: for each method row family and setting, the pooled success rate
/// (with its interval as light lines) against the samples its policies trained on; the control
/// rows as horizontal lines across the range.
fn learning_curve_chart(plan: &Plan, c: &Collected, path: &Path) -> Result<(), ExperimentError> {
    use crate::util::chart::{line_chart, Axes, Series};
    /// A polyline, its colour and its legend entry.
    type Line = (Vec<(f64, f64)>, [u8; 3], Option<String>);
    /// One curve: the rate, its interval's lower and upper ends, its colour and name.
    struct Curve {
        mean: Vec<(f64, f64)>,
        lo: Vec<(f64, f64)>,
        hi: Vec<(f64, f64)>,
        color: [u8; 3],
        name: String,
    }
    /// A point: samples, rate and its interval.
    type Point = (f64, f64, Option<(f64, f64)>);
    const COLORS: [[u8; 3]; 6] = [
        [200, 40, 40],
        [40, 80, 200],
        [200, 130, 0],
        [120, 40, 160],
        [0, 140, 140],
        [150, 90, 40],
    ];
    let mut curves: Vec<Curve> = Vec::new();
    let mut k = 0;
    for m in &plan.experiment.methods {
        for s in &plan.experiment.settings {
            let mut pts: Vec<Point> = c
                .entries
                .iter()
                .filter(|e| {
                    e.setting == s.name
                        && !e.control
                        && e.finished > 0
                        && e.method.starts_with(&format!("{} @ ", m.name))
                })
                .filter_map(|e| Some((e.train_samples?, e.pooled_rate, e.interval95)))
                .collect();
            if pts.is_empty() {
                continue;
            }
            pts.sort_by(|a, b| a.0.total_cmp(&b.0));
            let color = COLORS[k % COLORS.len()];
            k += 1;
            curves.push(Curve {
                mean: pts.iter().map(|p| (p.0, p.1)).collect(),
                lo: pts
                    .iter()
                    .map(|p| (p.0, p.2.map_or(p.1, |i| i.0)))
                    .collect(),
                hi: pts
                    .iter()
                    .map(|p| (p.0, p.2.map_or(p.1, |i| i.1)))
                    .collect(),
                color,
                name: format!("{} {}", m.name, s.name),
            });
        }
    }
    let (x0, x1) = curves
        .iter()
        .flat_map(|c| c.mean.iter().map(|p| p.0))
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
            (a.min(x), b.max(x))
        });
    let mut flat: Vec<Line> = Vec::new();
    for Curve {
        mean,
        lo,
        hi,
        color,
        name,
    } in curves
    {
        let light = color.map(|v| ((v as u16 + 2 * 255) / 3) as u8);
        flat.push((lo, light, None));
        flat.push((hi, light, None));
        flat.push((mean, color, Some(name)));
    }
    if x0.is_finite() {
        for e in c.entries.iter().filter(|e| e.control && e.finished > 0) {
            let color = if e.method.starts_with("Operator") {
                [40, 160, 60]
            } else {
                [150, 150, 150]
            };
            flat.push((
                vec![(x0, e.pooled_rate), (x1, e.pooled_rate)],
                color,
                Some(format!("{} {}", e.method, e.setting)),
            ));
        }
    }
    // Fixes the y axis to [0, 1].
    flat.push((
        vec![(x0.min(0.0), 0.0), (x0.min(0.0), 1.0)],
        [255, 255, 255],
        None,
    ));
    let series: Vec<Series<'_>> = flat
        .iter()
        .map(|(points, color, name)| Series {
            points,
            color: *color,
            label: name.as_deref(),
        })
        .collect();
    let (w, h) = (900u32, 460u32);
    let axes = Axes {
        title: "success rate against training samples (light: 95 % interval)",
        x: "training samples",
        y: "success rate",
        log_y: false,
    };
    let img = line_chart(w, h, &axes, &series).map_err(|e| ExperimentError::file(path, e))?;
    crate::sensor::output::write_rgb_png(path, w, h, &img)
        .map_err(|e| ExperimentError::file(path, e))
}

/// Whether `dir` looks like a sweep directory (has a plan).
pub fn is_sweep_dir(dir: &Path) -> bool {
    dir.join(SweepDirs::PLAN).is_file()
}
