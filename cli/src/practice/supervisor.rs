//! The running services: started, restarted when they die (like systemd's
//! `Restart=on-failure`), stopped in order; `services.json` every second.

use super::*;

/// The running services and their restarts.
pub(super) struct Supervisor {
    pub(super) plan: Plan,
    pub(super) logs: PathBuf,
    pub(super) running: BTreeMap<Role, Service>,
    pub(super) restarts: BTreeMap<Role, u32>,
    /// When each service was last restarted, within [`RESTART_WINDOW`].
    pub(super) recent: BTreeMap<Role, std::collections::VecDeque<Instant>>,
}

#[derive(Serialize)]
pub(super) struct RunState<'a> {
    pub(super) services: BTreeMap<&'a str, ServiceState>,
    /// Step records the controller published (numbers 0 to this, exclusive).
    pub(super) steps_published: u64,
    /// Steps the trainer has stored, every one below this number.
    pub(super) steps_stored: u64,
}

#[derive(Serialize)]
pub(super) struct ServiceState {
    pub(super) pid: Option<u32>,
    pub(super) restarts: u32,
    pub(super) log: String,
}

impl Supervisor {
    pub(super) fn start(&mut self, role: Role, seen: &Seen) -> Result<()> {
        let restarts = self.restarts.get(&role).copied().unwrap_or(0);
        let recorder_starts = self.restarts.get(&Role::Recorder).copied().unwrap_or(0);
        let args = self.plan.args(role, seen, recorder_starts);
        let log = self.logs.join(format!("{}.log", role.binary()));
        let mut service = Service::start_supervised(role.binary(), &args, &log)?;
        if role == Role::Recorder {
            let ready = self.plan.out.join(".recorder-ready");
            wait_for_file(&mut service, &ready, Duration::from_secs(30))?;
            let _ = std::fs::remove_file(&ready);
        }
        tracing::debug!(service = role.binary(), restarts, "started");
        self.running.insert(role, service);
        self.write_state(seen)
    }

    /// `DIR/services.json` (every second): each service's pid, restarts and log, and the
    /// steps the controller published and the trainer has stored, for operators and tests.
    pub(super) fn write_state(&self, seen: &Seen) -> Result<()> {
        let services: BTreeMap<&str, ServiceState> = Role::ALL
            .iter()
            .map(|r| {
                (
                    r.binary(),
                    ServiceState {
                        pid: self.running.get(r).and_then(Service::pid),
                        restarts: self.restarts.get(r).copied().unwrap_or(0),
                        log: self
                            .logs
                            .join(format!("{}.log", r.binary()))
                            .display()
                            .to_string(),
                    },
                )
            })
            .collect();
        let state = RunState {
            services,
            steps_published: seen.next_step,
            steps_stored: seen.progress.map_or(0, |p| p.steps_through),
        };
        let path = self.plan.out.join("services.json");
        let tmp = path.with_extension("json.tmp");
        std::fs::write(&tmp, serde_json::to_string_pretty(&state)? + "\n")?;
        std::fs::rename(&tmp, &path)?;
        Ok(())
    }

    /// Restarts whatever died; true when the sensors finished the run.
    pub(super) fn check(&mut self, seen: &Seen) -> Result<bool> {
        for role in Role::ALL {
            let Some(service) = self.running.get_mut(&role) else {
                continue;
            };
            let Some(status) = service.try_wait()? else {
                continue;
            };
            self.running.remove(&role);
            if role == Role::Sensors && status.success() {
                return Ok(true);
            }
            let n = self.restarts.entry(role).or_insert(0);
            *n += 1;
            let recent = self.recent.entry(role).or_default();
            recent.retain(|t| t.elapsed() < RESTART_WINDOW);
            recent.push_back(Instant::now());
            if recent.len() > MAX_RESTARTS {
                bail!(
                    "{} keeps exiting ({status}, {MAX_RESTARTS} restarts within {:?}): see {}",
                    role.binary(),
                    RESTART_WINDOW,
                    self.logs.join(format!("{}.log", role.binary())).display()
                );
            }
            tracing::warn!(
                "{} exited ({status}): restarting it (restart {n}; log {})",
                role.binary(),
                self.logs.join(format!("{}.log", role.binary())).display()
            );
            std::thread::sleep(RESTART_AFTER);
            self.start(role, seen)?;
        }
        Ok(false)
    }

    /// Stops the services, the car first and the recorder last.
    pub(super) fn stop_all(&mut self, seen: &Seen) {
        for role in Role::ALL.iter().rev() {
            if let Some(mut s) = self.running.remove(role) {
                let grace = if *role == Role::Trainer {
                    Duration::from_secs(60)
                } else {
                    Duration::from_secs(20)
                };
                match s.stop(grace) {
                    Ok(status) if status.success() => {}
                    Ok(status) => tracing::warn!("{} stopped with {status}", role.binary()),
                    Err(e) => tracing::warn!("cannot stop {}: {e:#}", role.binary()),
                }
            }
        }
        let _ = self.write_state(seen);
    }
}
