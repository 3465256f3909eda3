//! `fastrlap sweep`: one method over several tracks and seeds, each pair a `fastrlap
//! experiment` process of its own, as many at once as there are cores; then one table and
//! one chart over seeds per track. A result is a claim over seeds, not one run's luck.

mod compare;
pub mod summary;

use std::collections::VecDeque;
use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Mutex;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Args;
use serde::{Deserialize, Serialize};

use crate::experiment::Method;
pub use compare::compare;
pub use summary::load;

#[derive(Args)]
pub struct SweepArgs {
    /// Tracks, comma-separated: names of the shipped tracks (tracks/NAME.toml) or track
    /// files.
    #[arg(long, value_delimiter = ',', required = true)]
    pub tracks: Vec<String>,
    /// Seeds: a range A..B (B not included) or a comma-separated list.
    #[arg(long, default_value = "0..5", value_parser = parse_seeds)]
    pub seeds: Seeds,
    /// Simulated minutes of practice per run.
    #[arg(long, default_value_t = 20.0)]
    pub minutes: f64,
    /// Runs at once [default: one per core]; each trains on one thread.
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Folder for the sweep: DIR/TRACK/seed-S/ per run, DIR/sweep.json, DIR/sweep.md and
    /// DIR/sweep.png. A run already there with the same command line is kept, so an
    /// interrupted sweep goes on where it stopped.
    #[arg(long)]
    pub out: PathBuf,
    /// The fastrlap that runs each experiment [default: this one]: another build, to sweep
    /// the commit before a change with the same command. It must know the options given
    /// and the config it reads (a config with a newer setting is refused by an older build:
    /// give it its own with --config).
    #[arg(long)]
    pub binary: Option<PathBuf>,
    #[command(flatten)]
    pub method: Method,
}

/// The seeds of a sweep, in order.
#[derive(Debug, Clone, PartialEq)]
pub struct Seeds(pub Vec<u64>);

fn parse_seeds(s: &str) -> Result<Seeds, String> {
    let seeds: Vec<u64> = if let Some((a, b)) = s.split_once("..") {
        let a: u64 = a
            .trim()
            .parse()
            .map_err(|_| format!("{a:?} is not a seed"))?;
        let b: u64 = b
            .trim()
            .parse()
            .map_err(|_| format!("{b:?} is not a seed"))?;
        (a..b).collect()
    } else {
        s.split(',')
            .map(|v| v.trim().parse().map_err(|_| format!("{v:?} is not a seed")))
            .collect::<Result<_, _>>()?
    };
    if seeds.is_empty() {
        return Err(format!(
            "{s:?} holds no seed (a range A..B includes A, not B)"
        ));
    }
    let mut sorted = seeds.clone();
    sorted.sort_unstable();
    sorted.dedup();
    if sorted.len() != seeds.len() {
        return Err(format!("{s:?} names a seed twice"));
    }
    Ok(Seeds(seeds))
}

/// A track by name (tracks/NAME.toml) or by file.
fn track_file(track: &str) -> Result<PathBuf> {
    let path = PathBuf::from(track);
    if path.extension().is_some() || path.components().count() > 1 {
        if !path.is_file() {
            bail!("track file {} does not exist", path.display());
        }
        return Ok(path);
    }
    let shipped = Path::new("tracks").join(format!("{track}.toml"));
    if !shipped.is_file() {
        bail!(
            "no track {track:?}: neither a file nor tracks/{track}.toml (run from the \
             project's folder, or give the file)"
        );
    }
    Ok(shipped)
}

/// One run of the sweep as it is planned.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct RunPlan {
    /// The track's name (its file's stem).
    pub track: String,
    pub seed: u64,
    /// Relative to the sweep's folder.
    pub dir: PathBuf,
    /// The experiment's command line after the binary.
    pub args: Vec<String>,
}

/// `DIR/sweep.json`: what was swept, and where and from what it ran.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SweepFile {
    pub format: u32,
    pub tracks: Vec<String>,
    pub seeds: Vec<u64>,
    pub minutes: f64,
    /// The method's options, as command-line words.
    pub method: Vec<String>,
    pub runs: Vec<RunPlan>,
    /// `git describe` of the folder it ran in (with -dirty for uncommitted changes), or
    /// "unknown"; not known where --binary named another build.
    pub commit: String,
    pub binary: String,
    pub cpu: String,
    pub cores: usize,
    pub jobs: usize,
    /// UTC, RFC 3339.
    pub started: String,
    pub wall_s: f64,
}

const COMMAND_FILE: &str = "command.json";

fn words(args: &[OsString]) -> Vec<String> {
    args.iter()
        .map(|w| w.to_string_lossy().into_owned())
        .collect()
}

fn plan(args: &SweepArgs) -> Result<Vec<(RunPlan, PathBuf)>> {
    let mut runs = Vec::new();
    let mut names = Vec::new();
    for track in &args.tracks {
        let file = track_file(track)?;
        let name = file
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .context("a track file needs a name")?;
        if names.contains(&name) {
            bail!("track {name:?} is given twice");
        }
        names.push(name.clone());
        for &seed in &args.seeds.0 {
            let dir = PathBuf::from(&name).join(format!("seed-{seed}"));
            let mut cmd = vec![
                OsString::from("experiment"),
                "--track".into(),
                file.clone().into(),
                "--minutes".into(),
                args.minutes.to_string().into(),
                "--seed".into(),
                seed.to_string().into(),
                "--out".into(),
                args.out.join(&dir).into(),
            ];
            cmd.extend(args.method.to_args());
            runs.push((
                RunPlan {
                    track: name.clone(),
                    seed,
                    dir,
                    args: words(&cmd),
                },
                file.clone(),
            ));
        }
    }
    Ok(runs)
}

/// Whether `dir` holds a finished run of exactly this command line.
fn done(dir: &Path, run: &RunPlan) -> bool {
    let same = std::fs::read_to_string(dir.join(COMMAND_FILE))
        .ok()
        .and_then(|t| serde_json::from_str::<Vec<String>>(&t).ok())
        .is_some_and(|a| a == run.args);
    same && dir.join("metrics.json").is_file()
}

/// The CPU's name, family and model, and its widest vector instructions: the trainer's
/// kernels and ONNX Runtime choose theirs by CPU, so a run is the same again from its seed
/// only on a CPU with the same ones.
fn cpu_model() -> String {
    match std::fs::read_to_string("/proc/cpuinfo") {
        Ok(info) => describe_cpu(&info),
        Err(_) => std::env::consts::ARCH.to_string(),
    }
}

fn describe_cpu(cpuinfo: &str) -> String {
    let field = |name: &str| {
        cpuinfo
            .lines()
            .filter_map(|l| l.split_once(':'))
            .find(|(k, _)| k.trim() == name)
            .map(|(_, v)| v.trim())
    };
    let name = field("model name").unwrap_or(std::env::consts::ARCH);
    let flags: Vec<&str> = field("flags").unwrap_or("").split_whitespace().collect();
    let vector = ["avx512f", "avx2"]
        .into_iter()
        .find(|f| flags.contains(f))
        .map(|f| if f == "avx512f" { "AVX-512" } else { "AVX2" });
    let mut about = Vec::new();
    if let (Some(family), Some(model)) = (field("cpu family"), field("model")) {
        about.push(format!("family {family}, model {model}"));
    }
    about.extend(vector.map(String::from));
    if about.is_empty() {
        name.to_string()
    } else {
        format!("{name} ({})", about.join(", "))
    }
}

fn commit() -> String {
    Command::new("git")
        .args(["describe", "--always", "--dirty"])
        .stderr(Stdio::null())
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_else(|| "unknown".to_string())
}

fn now_utc() -> String {
    Command::new("date")
        .args(["-u", "+%Y-%m-%dT%H:%M:%SZ"])
        .output()
        .ok()
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_default()
}

/// Runs one experiment process, its output into DIR/log.txt.
fn run_one(binary: &Path, out: &Path, run: &RunPlan) -> Result<()> {
    let dir = out.join(&run.dir);
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let _ = std::fs::remove_file(dir.join("metrics.json"));
    std::fs::write(
        dir.join(COMMAND_FILE),
        serde_json::to_string_pretty(&run.args)? + "\n",
    )?;
    let log_path = dir.join("log.txt");
    let log = std::fs::File::create(&log_path)
        .with_context(|| format!("cannot create {}", log_path.display()))?;
    let status = Command::new(binary)
        .args(&run.args)
        .env("RAYON_NUM_THREADS", "1")
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log)
        .status()
        .with_context(|| format!("cannot start {}", binary.display()))?;
    if !status.success() {
        bail!(
            "{} {}: {status}; see {}",
            run.track,
            run.seed,
            log_path.display()
        );
    }
    Ok(())
}

pub fn run(args: SweepArgs) -> Result<()> {
    if args.minutes.is_nan() || args.minutes <= 0.0 {
        bail!("--minutes must be positive, not {}", args.minutes);
    }
    let started = Instant::now();
    let started_at = now_utc();
    // What ran is the tree at the start: the folder may change while a sweep runs.
    let commit = if args.binary.is_some() {
        "not known (--binary)".to_string()
    } else {
        commit()
    };
    let binary = match &args.binary {
        Some(b) => b.clone(),
        None => std::env::current_exe().context("cannot find this program's path")?,
    };
    let runs = plan(&args)?;
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let jobs = args.jobs.unwrap_or(cores).max(1);
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let (kept, todo): (Vec<_>, Vec<_>) = runs
        .iter()
        .map(|(r, _)| r.clone())
        .partition(|r| done(&args.out.join(&r.dir), r));
    println!(
        "sweep: {} tracks x {} seeds, {} simulated minutes each: {} runs to do, {} kept from \
         before, {jobs} at once -> {}",
        args.tracks.len(),
        args.seeds.0.len(),
        args.minutes,
        todo.len(),
        kept.len(),
        args.out.display()
    );
    let total = todo.len();
    let queue = Mutex::new(todo.into_iter().collect::<VecDeque<_>>());
    let failures = Mutex::new(Vec::new());
    let finished = Mutex::new(0usize);
    std::thread::scope(|s| {
        for _ in 0..jobs.min(total.max(1)) {
            s.spawn(|| {
                loop {
                    let Some(run) = queue.lock().expect("queue").pop_front() else {
                        return;
                    };
                    let t = Instant::now();
                    let result = run_one(&binary, &args.out, &run).and_then(|()| {
                        summary::load_run(&args.out.join(&run.dir)).map(|m| summary::one_line(&m))
                    });
                    let mut n = finished.lock().expect("count");
                    *n += 1;
                    match result {
                        Ok(line) => println!(
                            "[{}/{total}] {} seed {}: {line} ({:.0} s)",
                            *n,
                            run.track,
                            run.seed,
                            t.elapsed().as_secs_f64()
                        ),
                        Err(e) => {
                            println!(
                                "[{}/{total}] {} seed {}: failed: {e:#}",
                                *n, run.track, run.seed
                            );
                            failures.lock().expect("failures").push(format!("{e:#}"));
                        }
                    }
                }
            });
        }
    });
    let failures = failures.into_inner().expect("failures");
    let file = SweepFile {
        format: 1,
        tracks: runs
            .iter()
            .map(|(r, _)| r.track.clone())
            .fold(Vec::new(), |mut v, t| {
                if !v.contains(&t) {
                    v.push(t);
                }
                v
            }),
        seeds: args.seeds.0.clone(),
        minutes: args.minutes,
        method: words(&args.method.to_args()),
        runs: runs.into_iter().map(|(r, _)| r).collect(),
        commit,
        binary: binary.display().to_string(),
        cpu: cpu_model(),
        cores,
        jobs,
        started: started_at,
        wall_s: started.elapsed().as_secs_f64(),
    };
    let path = args.out.join("sweep.json");
    std::fs::write(&path, serde_json::to_string_pretty(&file)? + "\n")
        .with_context(|| format!("cannot write {}", path.display()))?;
    if !failures.is_empty() {
        bail!(
            "{} of the sweep's runs failed (the others are kept; run the same command again to \
             retry them):\n  {}",
            failures.len(),
            failures.join("\n  ")
        );
    }
    let sweep = load(&args.out)?;
    let table = summary::table(&sweep);
    std::fs::write(args.out.join("sweep.md"), &table)?;
    summary::chart(&sweep, None, &args.out.join("sweep.png"))?;
    print!("\n{table}");
    println!(
        "\n-> {}, {}, {}",
        path.display(),
        args.out.join("sweep.md").display(),
        args.out.join("sweep.png").display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeds_are_a_range_or_a_list() {
        assert_eq!(parse_seeds("0..3").unwrap(), Seeds(vec![0, 1, 2]));
        assert_eq!(parse_seeds("4, 1,7").unwrap(), Seeds(vec![4, 1, 7]));
        assert!(parse_seeds("3..3").unwrap_err().contains("no seed"));
        assert!(parse_seeds("1,1").unwrap_err().contains("twice"));
        assert!(parse_seeds("a..3").unwrap_err().contains("\"a\""));
    }

    #[test]
    fn the_cpu_is_named_with_its_family_and_vector_instructions() {
        let zen5 = "processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 26\nmodel\t\t: 2\n\
                    model name\t: AMD EPYC\nflags\t\t: fpu sse2 avx2 fma avx512f avx512_bf16\n";
        assert_eq!(describe_cpu(zen5), "AMD EPYC (family 26, model 2, AVX-512)");
        let avx2 = "cpu family\t: 6\nmodel\t\t: 85\nmodel name\t: Xeon\nflags\t\t: sse2 avx2\n";
        assert_eq!(describe_cpu(avx2), "Xeon (family 6, model 85, AVX2)");
        assert_eq!(describe_cpu("model name\t: Cortex-A78AE\n"), "Cortex-A78AE");
    }

    #[test]
    fn an_unknown_track_is_named() {
        let e = track_file("no-such-track").unwrap_err().to_string();
        assert!(e.contains("no-such-track"), "{e}");
        let e = track_file("nowhere/t.toml").unwrap_err().to_string();
        assert!(e.contains("nowhere/t.toml"), "{e}");
    }
}
