//! Closed-loop evaluation: replaying a staged demonstration through `evaluate` counts exactly the
//! rounds, grasps and attempts the demonstration's monitors counted, deterministically.

use std::collections::VecDeque;

use idp3::demos::{generate_one, DemoConfig};
use idp3::eval::{evaluate, EvalConfig};
use idp3::policy::runtime::{Observation, Policy, PolicyError};
use idp3::scene::Scene;
use idp3::sensor::View;
use idp3::sim::task::TaskKind;
use idp3::util::rng::Rng;

/// Plays recorded actions back in chunks, ignoring what it sees.
struct Replay {
    actions: VecDeque<Vec<f32>>,
    all: Vec<Vec<f32>>,
    frames_seen: usize,
}

impl Policy for Replay {
    fn reset(&mut self) {
        self.actions = self.all.iter().cloned().collect();
    }
    fn observe(&mut self, obs: &Observation) -> Result<(), PolicyError> {
        assert_eq!(obs.points.len(), 64);
        assert_eq!(obs.state.len(), 32);
        self.frames_seen += 1;
        Ok(())
    }
    fn n_obs_steps(&self) -> usize {
        2
    }
    fn num_points(&self) -> usize {
        64
    }
    fn act(&mut self, obs: &Observation) -> Result<Vec<Vec<f32>>, PolicyError> {
        self.observe(obs)?;
        let n = self.actions.len().min(15);
        let mut chunk: Vec<Vec<f32>> = self.actions.drain(..n).collect();
        if chunk.is_empty() {
            chunk.push(self.all.last().cloned().unwrap_or_default());
        }
        Ok(chunk)
    }
}

#[test]
fn evaluation_counts_what_the_staged_episode_counted() {
    let scene = Scene::lab();
    let seed = 21;
    // The evaluator's first episode runs the scene instance of this seed.
    let episode_seed = Rng::derive(seed, "eval-0").next_u64();
    let dir = std::env::temp_dir().join(format!("idp3-eval-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let demo = dir.join("demo.mcap");
    let config = DemoConfig {
        rounds: 2,
        max_seconds: 80.0,
        points: 500,
        ..DemoConfig::default()
    };
    let (stats, seconds, _) = generate_one(
        &scene,
        "lab",
        TaskKind::PickPlace,
        View::Ego,
        episode_seed,
        0,
        &config,
        &demo,
        &mut |_, _| {},
    )
    .unwrap();
    let (_, frames) = idp3::record::read_episode(&demo).unwrap();
    let ticks = frames.len() as u64;
    assert!((seconds - ticks as f64 / 15.0).abs() < 1e-9);
    let actions: Vec<Vec<f32>> = frames.iter().map(|f| f.action.clone()).collect();
    let mut results = Vec::new();
    for run in 0..2 {
        let mut policy = Replay {
            actions: VecDeque::new(),
            all: actions.clone(),
            frames_seen: 0,
        };
        let out = dir.join(format!("eval{run}"));
        let s = evaluate(
            &mut policy,
            &scene,
            TaskKind::PickPlace,
            View::Ego,
            seed,
            &EvalConfig {
                episodes: 1,
                steps: ticks,
                ..EvalConfig::default()
            },
            &out,
            |_, _, _| {},
        )
        .unwrap();
        assert_eq!(
            (s.rounds, s.successes, s.attempts),
            (stats.rounds, stats.successes, stats.attempts)
        );
        assert_eq!(s.grasps, format!("{}/{}", stats.successes, stats.attempts));
        // Frames are taken only for policy calls and the tick before each.
        assert!(policy.frames_seen as u64 <= 2 * (ticks / 15 + 1));
        assert!(out.join("eval.json").exists() && out.join("episodes.jsonl").exists());
        results.push((s.rounds, s.successes, s.attempts, s.episodes[0].sim_seconds));
    }
    assert_eq!(results[0], results[1]);
    std::fs::remove_dir_all(&dir).ok();
}
