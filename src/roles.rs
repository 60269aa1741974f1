//! The roles a run is made of, as values: a [`RoleSpec`] says which role, its id and how it
//! starts. The same spec runs the role in this process ([`RoleSpec::run`]: the `replay`,
//! `learner` and `actor` subcommands, and `train --in-process`) or becomes the command line of
//! a child process ([`RoleSpec::args`]: `train`'s default), so nothing re-parses arguments.

use crate::colocated::ColocatedReplay;
use anyhow::{Context, Result};
use latentdrive_actor::service::ActorOptions;
use latentdrive_common::config::Config;
use latentdrive_common::keys::Role;
use latentdrive_common::layout::RunDir;
use latentdrive_common::status::RoleStatus;
use latentdrive_learner::service::LearnerOptions;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

/// One role of a run.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RoleSpec {
    /// Replay, learner or actor.
    pub role: Role,
    /// Its id in keys (an actor's is a number: it also seeds its episodes).
    pub id: String,
    /// The learner starts from its newest checkpoint.
    pub resume: bool,
    /// Actor processes of the run (Ape-X's per-actor ε).
    pub actors: usize,
    /// The learner's updates or the actor's steps before it stops (0: none).
    pub limit: u64,
}

impl RoleSpec {
    /// A role with id `id`, no limit.
    pub fn new(role: Role, id: impl ToString) -> RoleSpec {
        RoleSpec {
            role,
            id: id.to_string(),
            resume: false,
            actors: 1,
            limit: 0,
        }
    }

    /// The roles `train` starts: the replay service, the learner, `run.actors` actors.
    pub fn of_run(cfg: &Config, resume: bool) -> Vec<RoleSpec> {
        let actors = cfg.run.actors;
        let mut out = vec![
            RoleSpec::new(Role::Replay, 0),
            RoleSpec {
                resume,
                ..RoleSpec::new(Role::Learner, 0)
            },
        ];
        out.extend((0..actors).map(|i| RoleSpec {
            actors,
            ..RoleSpec::new(Role::Actor, i)
        }));
        out
    }

    /// `replay-0`, `learner-0`, `actor-3`: its log file's name.
    pub fn name(&self) -> String {
        format!("{}-{}", self.role, self.id)
    }

    /// The command line that runs this role as a `latentdrive` child process.
    pub fn args(&self, config: &Path, verbose: bool) -> Vec<String> {
        let mut args = vec!["--config".to_string(), config.display().to_string()];
        if verbose {
            args.push("--verbose".into());
        }
        args.extend([self.role.to_string(), "--id".into(), self.id.clone()]);
        match self.role {
            Role::Learner => {
                if self.resume {
                    args.push("--resume".into());
                }
                if self.limit > 0 {
                    args.extend(["--max-updates".into(), self.limit.to_string()]);
                }
            }
            Role::Actor => {
                args.extend(["--actors".into(), self.actors.to_string()]);
                if self.limit > 0 {
                    args.extend(["--max-steps".into(), self.limit.to_string()]);
                }
            }
            _ => {}
        }
        args
    }

    /// Runs the role in this process until `shutdown` is set (or its limit is reached).
    pub fn run(&self, cfg: &Config, shutdown: Arc<AtomicBool>) -> Result<RoleStatus> {
        let id = self.id.clone();
        Ok(match self.role {
            Role::Replay => {
                RoleStatus::Replay(latentdrive_replay::service::run(cfg, &id, shutdown)?)
            }
            Role::Learner => {
                let opts = LearnerOptions {
                    id,
                    resume: self.resume,
                    max_updates: self.limit,
                };
                let status = if cfg.learner.colocated_replay {
                    let source = ColocatedReplay::factory(cfg);
                    latentdrive_learner::service::run_with(cfg, &opts, source, shutdown)?
                } else {
                    latentdrive_learner::service::run(cfg, &opts, shutdown)?
                };
                RoleStatus::Learner(status)
            }
            Role::Actor => {
                latentdrive_perception::encoder::set_threads(cfg.perception.threads);
                let opts = ActorOptions {
                    id: self
                        .id
                        .parse()
                        .with_context(|| format!("actor id `{}`: expected a number", self.id))?,
                    actors: self.actors,
                    max_steps: self.limit,
                };
                RoleStatus::Actor(latentdrive_actor::service::run(cfg, opts, shutdown)?)
            }
            other => anyhow::bail!("`{other}` is not a role a run is made of"),
        })
    }
}

/// How a role of `train` runs.
enum Running {
    Process {
        child: Child,
        args: Vec<String>,
        log: PathBuf,
        restarts: u32,
        last_start: Instant,
    },
    Thread(Option<std::thread::JoinHandle<()>>),
}

/// A role `train` started, and how it runs.
pub struct Worker {
    pub spec: RoleSpec,
    running: Running,
}

impl Worker {
    /// Starts `spec`: a child process (`--verbose` if `verbose`) logging into
    /// `<run>/logs/<name>.log` with the roles' configuration file, or `in_process` a thread
    /// stopped by `stop`.
    pub fn start(
        spec: &RoleSpec,
        cfg: &Config,
        config_file: &Path,
        run: &RunDir,
        (in_process, verbose): (bool, bool),
        stop: &Arc<AtomicBool>,
    ) -> Result<Worker> {
        let running = if in_process {
            let (spec, cfg, stop) = (spec.clone(), cfg.clone(), stop.clone());
            let handle = std::thread::Builder::new()
                .name(spec.name())
                .spawn(move || {
                    if let Err(e) = spec.run(&cfg, stop) {
                        tracing::error!(role = %spec.name(), error = %format!("{e:#}"), "role failed");
                    }
                })?;
            Running::Thread(Some(handle))
        } else {
            let args = spec.args(config_file, verbose);
            let log = run.logs().join(format!("{}.log", spec.name()));
            Running::Process {
                child: spawn_child(&args, &log)?,
                args,
                log,
                restarts: 0,
                last_start: Instant::now(),
            }
        };
        Ok(Worker {
            spec: spec.clone(),
            running,
        })
    }

    /// Restarts a child process that died (the learner with `--resume`).
    pub fn supervise(&mut self) -> Result<()> {
        let Running::Process {
            child,
            args,
            log,
            restarts,
            last_start,
        } = &mut self.running
        else {
            return Ok(());
        };
        let Ok(Some(status)) = child.try_wait() else {
            return Ok(());
        };
        if last_start.elapsed() < Duration::from_secs(2) {
            return Ok(()); // give a crashing role a moment before the next try
        }
        *restarts += 1;
        tracing::warn!(role = %self.spec.name(), %status, restarts = *restarts, log = %log.display(), "role exited; restarting it");
        if self.spec.role == Role::Learner && !self.spec.resume {
            self.spec.resume = true;
            args.push("--resume".into());
        }
        *child = spawn_child(args, log)?;
        *last_start = Instant::now();
        Ok(())
    }

    /// Stops it: SIGTERM and up to 20 s for a child process, a join for a thread.
    pub fn stop(&mut self) {
        match &mut self.running {
            Running::Process { child, .. } => stop_child(child, Duration::from_secs(20)),
            Running::Thread(handle) => {
                if let Some(h) = handle.take() {
                    let _ = h.join();
                }
            }
        }
        tracing::debug!(role = %self.spec.name(), "stopped");
    }
}

fn spawn_child(args: &[String], log: &Path) -> Result<Child> {
    let exe = std::env::current_exe().context("locating the latentdrive executable")?;
    let out = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
        .with_context(|| format!("opening {}", log.display()))?;
    let err = out.try_clone()?;
    Command::new(&exe)
        .args(args)
        .stdin(Stdio::null())
        .stdout(out)
        .stderr(err)
        .spawn()
        .with_context(|| format!("starting {} {}", exe.display(), args.join(" ")))
}

/// Asks a child to stop (SIGTERM), then kills it if it has not stopped within `patience`.
fn stop_child(child: &mut Child, patience: Duration) {
    let _ = Command::new("kill")
        .arg("-TERM")
        .arg(child.id().to_string())
        .status();
    let deadline = Instant::now() + patience;
    while Instant::now() < deadline {
        if let Ok(Some(_)) = child.try_wait() {
            return;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let _ = child.kill();
    let _ = child.wait();
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cli::{Cli, Command as Sub};
    use clap::Parser;

    #[test]
    fn a_runs_roles_become_command_lines_the_cli_reads_back() {
        let mut cfg = Config::default();
        cfg.run.actors = 2;
        let specs = RoleSpec::of_run(&cfg, true);
        let names: Vec<String> = specs.iter().map(RoleSpec::name).collect();
        assert_eq!(names, ["replay-0", "learner-0", "actor-0", "actor-1"]);
        let path = Path::new("runs/x/logs/roles.toml");
        for spec in &specs {
            let mut argv = vec!["latentdrive".to_string()];
            argv.extend(spec.args(path, false));
            let cli = Cli::try_parse_from(&argv).unwrap_or_else(|e| panic!("{argv:?}: {e}"));
            assert_eq!(cli.config.as_deref(), Some(path));
            let back = match cli.command {
                Sub::Replay(a) => RoleSpec::new(Role::Replay, a.id),
                Sub::Learner(a) => RoleSpec {
                    resume: a.resume,
                    limit: a.max_updates,
                    ..RoleSpec::new(Role::Learner, a.id)
                },
                Sub::Actor(a) => RoleSpec {
                    actors: a.actors,
                    limit: a.max_steps,
                    ..RoleSpec::new(Role::Actor, a.id)
                },
                other => panic!("{other:?}"),
            };
            assert_eq!(&back, spec);
        }
        let limited = RoleSpec {
            limit: 500,
            ..RoleSpec::new(Role::Learner, 0)
        };
        assert_eq!(
            limited.args(path, true)[2..],
            ["--verbose", "learner", "--id", "0", "--max-updates", "500"]
        );
    }
}
