//! The checkpoint file: every network, target and optimiser moment of both teams, and the
//! learner's counters. Written atomically (a temporary file, synced, then renamed over the
//! old one), so a learner killed mid-write leaves the previous checkpoint intact.
//!
//! The checkpoint it replaces is kept beside it as `checkpoint.prev.usgc`, so a file
//! found corrupt on resuming has a good one to fall back to ([`Checkpoint::load_or_previous`]).
//!
//! Format: the magic `USGc`, a little-endian u16 format version, bincode 2, then (from
//! version 6) the FNV-1a 64-bit hash of the bincode bytes, little-endian: a file whose
//! bytes changed after it was written, or that holds a non-finite value, does not load.

use crate::maddpg::TeamSpec;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};
use usg_bus_schema as bus;

const MAGIC: [u8; 4] = *b"USGc";
/// Version of the checkpoint layout.
/// 2: tensors hold their floats as little-endian byte strings (schema version 2).
/// 3: the UGVs' opponent pool.
/// 4: the UAVs' opponent pool (for the UGVs). Version 3 files still load, with an empty one.
/// 5: the interaction strategy μ_CI and its counters (`pdrm-maddpg-ci`). Version 4 files
/// still load, with none.
/// 6: version 5 and a checksum after it. Version 5 files still load, unchecked.
pub const CHECKPOINT_VERSION: u16 = 6;
/// The checkpoint's file name inside a run folder.
pub const FILE_NAME: &str = "checkpoint.usgc";
/// The checkpoint a run folder's latest replaced, kept to fall back to.
pub const PREVIOUS_FILE_NAME: &str = "checkpoint.prev.usgc";

/// FNV-1a, 64 bits: the checkpoint's checksum (a guard against damage, not an attacker).
fn fnv1a64(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

/// Counters that survive a restart.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Counters {
    /// Gradient updates of the UAV team (the learner's step).
    pub uav_updates: u64,
    pub ugv_updates: u64,
    /// Last published weights version.
    pub version: u64,
    /// Steps inserted into each team's pool.
    pub uav_steps: u64,
    pub ugv_steps: u64,
    /// Episodes the actors reported.
    pub episodes: u64,
    /// Transition batches received and decoded.
    pub batches: u64,
    /// Batches dropped because the subscriber queue was full, and their steps.
    pub dropped_batches: u64,
    pub dropped_steps: u64,
    /// Messages on the transitions keys that failed to decode or validate.
    pub rejected: u64,
    /// Batches that never arrived (gaps in an actor's sequence numbers).
    pub lost_batches: u64,
    /// Metrics messages from actors that failed to decode or were dropped.
    pub rejected_metrics: u64,
}

/// One team's learner state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TeamState {
    pub spec: TeamSpec,
    pub tensors: Vec<bus::Tensor>,
    pub opt_steps: Vec<u64>,
}

impl TeamState {
    /// The team's policy as a weights message, for evaluation: the averaged actors where
    /// the checkpoint holds them (`actor_average`), else the actors.
    pub fn weights(&self, team: bus::Team, version: u64) -> bus::Weights {
        let from = format!("{}.", crate::maddpg::policy_prefix(&self.tensors));
        let to = format!("{}.", usg_policy::ACTOR);
        bus::Weights {
            team,
            version,
            algo: self.spec.algo.clone(),
            incarnation: 0,
            scenario: String::new(),
            tensors: crate::maddpg::with_channel_marker(
                &self.spec,
                self.tensors
                    .iter()
                    .filter_map(|t| {
                        let rest = t.name.strip_prefix(&from)?;
                        Some(bus::Tensor {
                            name: format!("{to}{rest}"),
                            ..t.clone()
                        })
                    })
                    .collect(),
            ),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Checkpoint {
    /// The UAV algorithm (`maddpg`, `pdrm-maddpg`).
    pub algo: String,
    /// Name of the scenario trained on.
    pub scenario: String,
    pub seed: u64,
    pub counters: Counters,
    pub uav: TeamState,
    pub ugv: TeamState,
    /// The frozen UGV snapshots actors may draw as opponents.
    pub ugv_pool: crate::pool::OpponentPool,
    /// The frozen UAV snapshots the UGVs may meet (`uav_pool_every`).
    pub uav_pool: crate::pool::OpponentPool,
    /// μ_CI, its optimiser and counters (see `CiLearner::state`), for `pdrm-maddpg-ci`.
    pub ci: Option<(Vec<bus::Tensor>, Vec<u64>)>,
}

/// Version 4's layout: no CI state.
#[derive(Deserialize)]
struct CheckpointV4 {
    algo: String,
    scenario: String,
    seed: u64,
    counters: Counters,
    uav: TeamState,
    ugv: TeamState,
    ugv_pool: crate::pool::OpponentPool,
    uav_pool: crate::pool::OpponentPool,
}

impl From<CheckpointV4> for Checkpoint {
    fn from(c: CheckpointV4) -> Checkpoint {
        Checkpoint {
            algo: c.algo,
            scenario: c.scenario,
            seed: c.seed,
            counters: c.counters,
            uav: c.uav,
            ugv: c.ugv,
            ugv_pool: c.ugv_pool,
            uav_pool: c.uav_pool,
            ci: None,
        }
    }
}

impl From<CheckpointV3> for CheckpointV4 {
    fn from(c: CheckpointV3) -> CheckpointV4 {
        CheckpointV4 {
            algo: c.algo,
            scenario: c.scenario,
            seed: c.seed,
            counters: c.counters,
            uav: c.uav,
            ugv: c.ugv,
            ugv_pool: c.ugv_pool,
            uav_pool: crate::pool::OpponentPool::new(bus::Team::Uav, 0, 1),
        }
    }
}

/// Version 3's layout: no UAV pool.
#[derive(Deserialize)]
struct CheckpointV3 {
    algo: String,
    scenario: String,
    seed: u64,
    counters: Counters,
    uav: TeamState,
    ugv: TeamState,
    ugv_pool: crate::pool::OpponentPool,
}

/// The checkpoint file a POLICY argument means: the file itself, or `DIR/checkpoint.usgc`
/// for a `usg train` output folder.
pub fn resolve(path: &Path) -> PathBuf {
    if path.is_dir() {
        path.join(FILE_NAME)
    } else {
        path.to_path_buf()
    }
}

impl Checkpoint {
    /// Writes atomically to `path`.
    pub fn save(&self, path: &Path) -> Result<(), String> {
        let mut bytes = Vec::new();
        bytes.extend_from_slice(&MAGIC);
        bytes.extend_from_slice(&CHECKPOINT_VERSION.to_le_bytes());
        let body = bincode::serde::encode_to_vec(self, bincode::config::standard())
            .map_err(|e| format!("encoding checkpoint: {e}"))?;
        bytes.extend_from_slice(&body);
        bytes.extend_from_slice(&fnv1a64(&body).to_le_bytes());
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| format!("creating {}: {e}", dir.display()))?;
        }
        let tmp = path.with_extension("usgc.tmp");
        // A run folder's checkpoint keeps the one it replaces (a file elsewhere does not).
        let previous = (path.file_name() == Some(FILE_NAME.as_ref()) && path.exists())
            .then(|| path.with_file_name(PREVIOUS_FILE_NAME));
        let write = || -> std::io::Result<()> {
            let mut f = std::fs::File::create(&tmp)?;
            f.write_all(&bytes)?;
            f.sync_all()?;
            if let Some(prev) = &previous {
                std::fs::rename(path, prev)?;
            }
            std::fs::rename(&tmp, path)
        };
        write().map_err(|e| format!("writing checkpoint {}: {e}", path.display()))
    }

    /// Reads a checkpoint file (or a run folder's latest checkpoint).
    pub fn load(path: &Path) -> Result<Checkpoint, String> {
        let file = resolve(path);
        let bytes = std::fs::read(&file)
            .map_err(|e| format!("reading checkpoint {}: {e}", file.display()))?;
        if bytes.len() < 6 || bytes[..4] != MAGIC {
            return Err(format!("{} is not a USG checkpoint", file.display()));
        }
        let v = u16::from_le_bytes([bytes[4], bytes[5]]);
        let config = bincode::config::standard().with_limit::<{ 1 << 30 }>();
        let corrupt =
            |e: bincode::error::DecodeError| format!("{} is corrupt: {e}", file.display());
        // Older layouts load through the next one: version 3 gains an empty UAV pool,
        // version 4 no CI state.
        let old = match v {
            3 => Some(
                bincode::serde::decode_from_slice::<CheckpointV3, _>(&bytes[6..], config)
                    .map_err(corrupt)?
                    .0
                    .into(),
            ),
            4 => Some(
                bincode::serde::decode_from_slice::<CheckpointV4, _>(&bytes[6..], config)
                    .map_err(corrupt)?
                    .0,
            ),
            _ => None,
        };
        if let Some(c) = old {
            return Ok(c.into());
        }
        let body = match v {
            5 => &bytes[6..],
            CHECKPOINT_VERSION if bytes.len() >= 14 => {
                let (body, sum) = bytes[6..].split_at(bytes.len() - 14);
                let want = u64::from_le_bytes(sum.try_into().expect("8 bytes"));
                if fnv1a64(body) != want {
                    return Err(format!(
                        "{} is corrupt: its checksum does not match its contents",
                        file.display()
                    ));
                }
                body
            }
            CHECKPOINT_VERSION => return Err(format!("{} is corrupt: truncated", file.display())),
            _ => {
                return Err(format!(
                    "{} has checkpoint version {v}, this build reads versions 3 to \
                     {CHECKPOINT_VERSION}",
                    file.display()
                ));
            }
        };
        let (c, _): (Checkpoint, usize) =
            bincode::serde::decode_from_slice(body, config).map_err(corrupt)?;
        c.check_finite().map_err(|what| {
            format!(
                "{} is corrupt: {what} holds a non-finite value",
                file.display()
            )
        })?;
        Ok(c)
    }

    /// The name of the first tensor that holds a NaN or an infinity, if any.
    fn check_finite(&self) -> Result<(), String> {
        let bad = |who: &str, ts: &[bus::Tensor]| match ts
            .iter()
            .find(|t| t.data.iter().any(|x| !x.is_finite()))
        {
            Some(t) => Err(format!("the {who} tensor `{}`", t.name)),
            None => Ok(()),
        };
        bad("UAV", &self.uav.tensors)?;
        bad("UGV", &self.ugv.tensors)?;
        if let Some((ts, _)) = &self.ci {
            bad("μ_CI", ts)?;
        }
        for (who, pool) in [("UGV pool", &self.ugv_pool), ("UAV pool", &self.uav_pool)] {
            for m in &pool.members {
                bad(&format!("{who} snapshot {}", m.updates), &m.weights.tensors)?;
            }
        }
        Ok(())
    }

    /// A run folder's checkpoint for resuming: `OUT/checkpoint.usgc`, or where it does not
    /// load (corrupt, truncated, damaged, missing after a crash between two renames) the
    /// checkpoint it replaced, `OUT/checkpoint.prev.usgc`, with why in the second value.
    /// Neither loading is an error naming both.
    pub fn load_or_previous(out: &Path) -> Result<(Checkpoint, Option<String>), String> {
        let latest = Checkpoint::load(&out.join(FILE_NAME));
        let e = match latest {
            Ok(c) => return Ok((c, None)),
            Err(e) => e,
        };
        match Checkpoint::load(&out.join(PREVIOUS_FILE_NAME)) {
            Ok(c) => Ok((c, Some(e))),
            Err(e2) => Err(format!("{e}; and the one before it: {e2}")),
        }
    }
}

/// Both teams' trained actors of a checkpoint, deterministic (no exploration noise), for
/// `usg eval` and `usg record`.
pub struct CheckpointPolicy {
    label: String,
    uav: std::sync::Arc<usg_policy::TeamPolicy>,
    ugv: std::sync::Arc<usg_policy::TeamPolicy>,
}

impl CheckpointPolicy {
    /// Loads a checkpoint file or a run folder's latest checkpoint.
    pub fn load(path: &Path) -> Result<CheckpointPolicy, String> {
        let c = Checkpoint::load(path)?;
        let team = |s: &TeamState, team: bus::Team| {
            usg_policy::TeamPolicy::from_weights(
                &s.weights(team, c.counters.version),
                (s.spec.n, crate::policy_obs_dim(&s.spec), s.spec.act_dim),
            )
            .map(std::sync::Arc::new)
            .map_err(|e| format!("{}: {e}", path.display()))
        };
        Ok(CheckpointPolicy {
            label: format!(
                "{}@{} v{} ({} updates)",
                c.algo,
                path.display(),
                c.counters.version,
                c.counters.uav_updates
            ),
            uav: team(&c.uav, bus::Team::Uav)?,
            ugv: team(&c.ugv, bus::Team::Ugv)?,
        })
    }
}

struct Trained(std::sync::Arc<usg_policy::TeamPolicy>);

/// A trained UAV team with its channel (ALE and its ablations): empty at the start of an
/// episode, seeded when a commander's orders are given, carried from step to step, as the
/// actors carry it.
struct TrainedUavs {
    p: std::sync::Arc<usg_policy::TeamPolicy>,
    g: Vec<f32>,
    seeded: u64,
}

impl usg_sim::policy::UavPolicy for TrainedUavs {
    fn reset(&mut self, world: &usg_sim::World) {
        self.g = vec![0.0; self.p.channel()];
        self.seeded = world.orders_given();
    }
    fn act(&mut self, world: &usg_sim::World, obs: &[f32], actions: &mut [f32]) {
        if self.g.len() != self.p.channel() {
            self.g = vec![0.0; self.p.channel()];
        }
        if !self.g.is_empty() && self.seeded != world.orders_given() {
            usg_policy::ale::seed_channel(&mut self.g, &world.order_codes());
        }
        self.seeded = world.orders_given();
        self.p.act_channel(obs, &mut self.g, actions);
    }
}

impl usg_sim::policy::UgvPolicy for Trained {
    fn reset(&mut self, _world: &usg_sim::World) {}
    fn act(&mut self, _world: &usg_sim::World, obs: &[f32], actions: &mut [f32]) {
        self.0.act(obs, actions);
    }
}

impl usg_sim::eval::PolicyFactory for CheckpointPolicy {
    fn label(&self) -> String {
        self.label.clone()
    }
    fn uav(&self) -> Option<Box<dyn usg_sim::policy::UavPolicy>> {
        Some(Box::new(TrainedUavs {
            p: self.uav.clone(),
            g: Vec::new(),
            seeded: 0,
        }))
    }
    fn ugv(&self) -> Option<Box<dyn usg_sim::policy::UgvPolicy>> {
        Some(Box::new(Trained(self.ugv.clone())))
    }
}

impl CheckpointPolicy {
    /// Refuses a scenario whose team sizes or observation widths differ from the trained
    /// networks'.
    pub fn fits(&self, sc: &usg_sim::Scenario) -> Result<(), String> {
        let want = [
            ("UAV", sc.uav.count, sc.uav_obs_dim(), &self.uav),
            ("UGV", sc.ugv.count, sc.ugv_obs_dim(), &self.ugv),
        ];
        for (side, n, obs, p) in want {
            if p.n != n || p.obs_dim != obs {
                return Err(format!(
                    "{}: its {side} networks are for {} agents with {} observations, scenario `{}` has {n} with {obs}",
                    self.label, p.n, p.obs_dim, sc.name
                ));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pool::OpponentPool;

    fn sample() -> Checkpoint {
        let sc = usg_sim::Scenario::resolve("1").unwrap();
        let team = |spec: TeamSpec| TeamState {
            spec,
            tensors: vec![bus::Tensor {
                name: "actor.0.w".into(),
                shape: vec![1, 2],
                data: vec![0.5, -1.5],
            }],
            opt_steps: vec![7],
        };
        let mut ugv_pool = OpponentPool::new(bus::Team::Ugv, 10, 3);
        let mut uav_pool = OpponentPool::new(bus::Team::Uav, 20, 3);
        let w = |team| bus::Weights {
            team,
            version: 0,
            algo: "x".into(),
            incarnation: 0,
            scenario: String::new(),
            tensors: vec![],
        };
        ugv_pool.add(10, w(bus::Team::Ugv));
        uav_pool.add(20, w(bus::Team::Uav));
        Checkpoint {
            algo: "pdrm-maddpg".into(),
            scenario: sc.name.clone(),
            seed: 3,
            counters: Counters {
                uav_updates: 20,
                ..Counters::default()
            },
            uav: team(crate::uav_spec(crate::UavAlgo::PdrmMaddpg, &sc)),
            ugv: team(crate::ugv_spec(&sc)),
            ugv_pool,
            uav_pool,
            ci: Some((
                vec![bus::Tensor {
                    name: "mu_ci.0.w".into(),
                    shape: vec![1],
                    data: vec![0.25],
                }],
                vec![1, 2, 3],
            )),
        }
    }

    /// A checkpoint round-trips, and ones written before the CI state (version 4) and the
    /// UAV pool (version 3) existed still load, without them.
    #[test]
    fn round_trips_and_reads_versions_3_and_4() {
        let dir = std::env::temp_dir().join(format!("usg-ckpt-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let c = sample();
        let path = dir.join("now.usgc");
        c.save(&path).unwrap();
        assert_eq!(Checkpoint::load(&path).unwrap(), c);

        let cfg = bincode::config::standard();
        let all = bincode::serde::encode_to_vec(&c, cfg).unwrap();
        let ci_tail = bincode::serde::encode_to_vec(&c.ci, cfg).unwrap().len();
        let pool_tail = bincode::serde::encode_to_vec(&c.uav_pool, cfg)
            .unwrap()
            .len();
        let mut v4 = MAGIC.to_vec();
        v4.extend_from_slice(&4u16.to_le_bytes());
        v4.extend_from_slice(&all[..all.len() - ci_tail]);
        let old4 = dir.join("v4.usgc");
        std::fs::write(&old4, &v4).unwrap();
        let got = Checkpoint::load(&old4).unwrap();
        assert_eq!(got.ci, None);
        assert_eq!(got.uav_pool, c.uav_pool);
        assert_eq!(got.uav, c.uav);
        let mut v3 = MAGIC.to_vec();
        v3.extend_from_slice(&3u16.to_le_bytes());
        v3.extend_from_slice(&all[..all.len() - ci_tail - pool_tail]);
        let old = dir.join("v3.usgc");
        std::fs::write(&old, &v3).unwrap();
        let got = Checkpoint::load(&old).unwrap();
        assert!(got.uav_pool.members.is_empty());
        assert_eq!(got.ugv_pool, c.ugv_pool);
        assert_eq!((got.uav, got.counters), (c.uav.clone(), c.counters.clone()));

        // Other versions and truncated files are refused with the reason.
        let mut v2 = v3.clone();
        v2[4..6].copy_from_slice(&2u16.to_le_bytes());
        std::fs::write(&old, &v2).unwrap();
        let e = Checkpoint::load(&old).unwrap_err();
        assert!(e.contains("version 2"), "{e}");
        std::fs::write(&old, &v3[..v3.len() / 2]).unwrap();
        let e = Checkpoint::load(&old).unwrap_err();
        assert!(e.contains("corrupt"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }

    /// A damaged checkpoint does not load (a flipped byte, a cut, a NaN written into a
    /// tensor), and a run folder falls back to the checkpoint its latest replaced.
    #[test]
    fn a_damaged_checkpoint_is_refused_and_the_previous_one_taken() {
        let dir = std::env::temp_dir().join(format!("usg-ckpt-bad-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let mut c = sample();
        let path = dir.join(FILE_NAME);
        c.save(&path).unwrap();
        assert!(
            !dir.join(PREVIOUS_FILE_NAME).exists(),
            "a first save has none before it"
        );
        let older = c.counters.clone();
        c.counters.uav_updates += 100;
        c.save(&path).unwrap();
        let prev = Checkpoint::load(&dir.join(PREVIOUS_FILE_NAME)).unwrap();
        assert_eq!(prev.counters, older, "the previous checkpoint was not kept");
        assert_eq!(
            Checkpoint::load_or_previous(&dir).unwrap(),
            (c.clone(), None)
        );

        let good = std::fs::read(&path).unwrap();
        let mut flipped = good.clone();
        flipped[good.len() / 2] ^= 0x10;
        std::fs::write(&path, &flipped).unwrap();
        let e = Checkpoint::load(&path).unwrap_err();
        assert!(e.contains("checksum"), "{e}");
        let (got, why) = Checkpoint::load_or_previous(&dir).unwrap();
        assert_eq!(got.counters, older);
        assert!(why.is_some_and(|w| w.contains("checksum")));
        std::fs::write(&path, &good[..good.len() - 3]).unwrap();
        assert!(Checkpoint::load(&path).unwrap_err().contains("corrupt"));

        // A NaN saved with a valid checksum (a learner that wrote one) is refused too.
        let mut nan = c.clone();
        nan.ugv.tensors[0].data[0] = f32::NAN;
        let elsewhere = dir.join("nan.usgc");
        nan.save(&elsewhere).unwrap();
        let e = Checkpoint::load(&elsewhere).unwrap_err();
        assert!(e.contains("non-finite") && e.contains("UGV"), "{e}");

        // Neither loading: both named.
        std::fs::write(dir.join(PREVIOUS_FILE_NAME), b"USGc").unwrap();
        let e = Checkpoint::load_or_previous(&dir).unwrap_err();
        assert!(
            e.contains(FILE_NAME) && e.contains(PREVIOUS_FILE_NAME),
            "{e}"
        );
        std::fs::remove_dir_all(&dir).ok();
    }
}
