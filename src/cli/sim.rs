//! `idp3 sim` and `idp3 render`: a headless reaching run of a scene, and one rendered frame.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

use idp3::bench::sim::{reaching_run, SimReport};
use idp3::sensor::{L515Mode, NoiseConfig, View};

use super::{load_scene, progress_bar, sim_config, LiveArg};

#[derive(Args)]
pub(crate) struct SimArgs {
    /// Scene file (TOML); default: the embedded lab scene.
    #[arg(long)]
    scene: Option<PathBuf>,
    /// Simulated seconds.
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Physics steps per 1/15 s control period (default 16: a 4.17 ms step).
    #[arg(long)]
    substeps: Option<u32>,
    /// Print JSON instead of text.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    live: LiveArg,
}

#[derive(Args)]
pub(crate) struct RenderArgs {
    #[arg(long)]
    scene: Option<PathBuf>,
    /// Which camera: the robot's head camera or the scene's third-person camera.
    #[arg(long, value_enum, default_value_t = View::Ego)]
    view: View,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// L515 depth mode.
    #[arg(long, value_enum, default_value_t = ModeArg::Vga)]
    mode: ModeArg,
    /// Noise model: the L515 defaults, iDP3's settings (0.05 m minimum distance), or none.
    #[arg(long, value_enum, default_value_t = NoiseArg::Idp3)]
    noise: NoiseArg,
    /// Intrinsics calibration file (TOML: width height fx fy cx cy) overriding the mode's nominal ones.
    #[arg(long)]
    calibration: Option<PathBuf>,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Clone, Copy, clap::ValueEnum)]
pub(crate) enum ModeArg {
    Xga,
    Vga,
    Qvga,
}

impl From<ModeArg> for L515Mode {
    fn from(m: ModeArg) -> Self {
        match m {
            ModeArg::Xga => L515Mode::Xga,
            ModeArg::Vga => L515Mode::Vga,
            ModeArg::Qvga => L515Mode::Qvga,
        }
    }
}

#[derive(Clone, Copy, clap::ValueEnum)]
pub(crate) enum NoiseArg {
    L515,
    Idp3,
    None,
}

impl From<NoiseArg> for NoiseConfig {
    fn from(n: NoiseArg) -> Self {
        match n {
            NoiseArg::L515 => NoiseConfig::default(),
            NoiseArg::Idp3 => NoiseConfig::idp3(),
            NoiseArg::None => NoiseConfig::zero(),
        }
    }
}

pub(crate) fn print_sim_report(r: &SimReport) {
    println!("scene               {}", r.scene);
    println!("sim seconds         {:.2}", r.sim_seconds);
    println!("wall seconds        {:.3}", r.wall_seconds);
    println!("real-time factor    {:.1}x", r.realtime_factor);
    println!(
        "physics step        {:.3} ms ({} steps, {:.0} steps/s, {} solver iteration)",
        r.physics_step_s * 1e3,
        r.steps,
        r.steps_per_s,
        r.solver_iterations
    );
    println!(
        "mean contacts       {:.2} (robot-environment {:.2})",
        r.mean_contacts, r.mean_robot_contacts
    );
    println!(
        "tracking RMS (arms) {:.5} rad (worst {} {:.5})",
        r.tracking_rms_rad, r.tracking_worst_joint, r.tracking_worst_rms_rad
    );
    println!(
        "tracking RMS hands  {:.5} rad, waist/head {:.5} rad",
        r.hand_tracking_rms_rad, r.trunk_tracking_rms_rad
    );
    for (name, d) in &r.object_displacement_m {
        println!("{name:<19} moved {:.2} mm", d * 1e3);
    }
}

pub(crate) fn cmd_sim(a: SimArgs) -> Result<()> {
    let (scene, model) = load_scene(a.scene.as_deref())?;
    if !(a.seconds > 0.0 && a.seconds.is_finite()) {
        anyhow::bail!("--seconds must be a positive number, got {}", a.seconds);
    }
    let config = sim_config(a.substeps);
    let ticks = (a.seconds / config.control_period).round() as u64;
    let live = a.live.start(scene.robot.as_deref())?;
    let pb = progress_bar(ticks, "{bar:40} {pos}/{len} ticks {msg}", a.json);
    let (report, _) = reaching_run(
        &scene,
        model,
        config,
        a.seed,
        a.seconds,
        live.as_ref(),
        |i, _| pb.set_position(i),
    )?;
    pb.finish_and_clear();
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_sim_report(&report);
    }
    Ok(())
}

pub(crate) fn cmd_render(a: RenderArgs) -> Result<()> {
    let (scene, model) = load_scene(a.scene.as_deref())?;
    let intrinsics = match &a.calibration {
        Some(p) => Some(idp3::sensor::Intrinsics::load(p)?),
        None => None,
    };
    let shot = idp3::sensor::snapshot::Snapshot {
        view: a.view,
        mode: a.mode.into(),
        intrinsics,
        noise: a.noise.into(),
        seed: a.seed,
    };
    let files = idp3::sensor::snapshot::render_snapshot(&scene, model, &shot, &a.out)?;
    for f in files {
        println!("{}", f.display());
    }
    Ok(())
}
