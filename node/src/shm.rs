//! Clean-up of an iceoryx2 domain's shared-memory files (the launcher's and the tests').

use std::path::{Path, PathBuf};

use iceoryx2::config::Config;
use iceoryx2::node::{Node, NodeView};
use iceoryx2::prelude::*;

use crate::channel::iceoryx_config;

/// Where iceoryx2 keeps the shared memory of a domain (its file prefix).
const SHM_DIR: &str = "/dev/shm";

/// Whether `prefix` names a domain of the stack's own: not iceoryx2's default
/// prefix (shared by every program on the machine), nor an empty one.
fn is_own_domain(prefix: &str) -> bool {
    !prefix.is_empty() && prefix != "iox2_"
}

/// Removes the `global_mgmt` file of the iceoryx2 domain `prefix` (iceoryx2
/// itself never does) when no node of the domain is left, alive or dead;
/// returns whether it did. The caller has dropped its own nodes. iceoryx2's
/// default prefix is shared by every program on the machine and never
/// touched; nor is an empty one.
pub fn remove_domain_if_unused(prefix: &str) -> bool {
    if !is_own_domain(prefix) {
        return false;
    }
    let Ok(cfg) = iceoryx_config(Some(prefix)) else {
        return false;
    };
    let mut nodes = 0usize;
    if Node::<ipc::Service>::list(&cfg, |_| {
        nodes += 1;
        CallbackProgression::Continue
    })
    .is_err()
        || nodes > 0
    {
        return false;
    }
    remove_shm_files(prefix, |name| name.ends_with(".global_mgmt")) > 0
}

/// Removes the files in `/dev/shm` whose name starts with `prefix` and for
/// which `remove` says so (every one with `|_| true`); returns how many.
pub fn remove_shm_files(prefix: &str, remove: impl Fn(&str) -> bool) -> usize {
    let Ok(entries) = std::fs::read_dir(SHM_DIR) else {
        return 0;
    };
    entries
        .flatten()
        .filter(|e| {
            e.file_name()
                .to_str()
                .is_some_and(|n| n.starts_with(prefix) && remove(n))
        })
        .filter(|e| std::fs::remove_file(e.path()).is_ok())
        .count()
}

/// Removes what iceoryx2 0.10 leaves of a dead node whose clean-up stopped
/// half-way; returns how many such nodes it removed.
///
/// A process killed while it creates a port leaves that port's tag half
/// written in its node's directory. iceoryx2's clean-up of the dead node
/// skips the half-written tag, removes the node's details, fails to remove
/// the directory (not empty) and gives up, leaving the node's monitor files.
/// Every later clean-up finds the node dead without details, falls back to
/// iceoryx2's global configuration (the default file prefix, not the
/// domain's), reports it cleaned up already, and the files stay for good.
///
/// Only such nodes are touched: dead (no process holds their monitor's lock)
/// and without details, in a domain of the stack's own (iceoryx2's default
/// prefix, shared by every program on the machine, is never touched). Call it
/// when no other process of the domain is left to clean up (the launcher, once
/// its children have exited), after [`Node::try_cleanup_dead_nodes`].
pub fn remove_half_cleaned_dead_nodes(cfg: &Config) -> usize {
    let prefix = cfg.global.prefix.to_string();
    if !is_own_domain(&prefix) {
        return 0;
    }
    let mut ids = Vec::new();
    let listed = Node::<ipc::Service>::list(cfg, |state| {
        if let NodeState::Dead(view) = state
            && view.details().is_none()
        {
            ids.push(view.id().value());
        }
        CallbackProgression::Continue
    });
    if listed.is_err() {
        return 0;
    }
    let node_dir = PathBuf::from(cfg.global.node_dir().to_string());
    let monitor_suffix = cfg.global.node.monitor_suffix.to_string();
    ids.into_iter()
        .filter(|&id| {
            let monitor = format!("{prefix}{id}{monitor_suffix}");
            let removed = remove_node_files(&node_dir, &prefix, &monitor, id);
            if removed {
                tracing::info!(node = %id, "removed a dead node that iceoryx2 had left half cleaned up");
            }
            removed
        })
        .count()
}

/// The node's directory (only the domain's files in it) and then its monitor
/// files, the context file last as iceoryx2 does.
fn remove_node_files(node_dir: &Path, prefix: &str, monitor: &str, id: u128) -> bool {
    let dir = node_dir.join(id.to_string());
    if let Ok(entries) = std::fs::read_dir(&dir) {
        for e in entries.flatten() {
            if e.file_name()
                .to_str()
                .is_some_and(|n| n.starts_with(prefix))
            {
                let _ = std::fs::remove_file(e.path());
            }
        }
        if std::fs::remove_dir(&dir).is_err() {
            return false;
        }
    }
    ["", "_owner_lock", "_context"].iter().all(|suffix| {
        match std::fs::remove_file(node_dir.join(format!("{monitor}{suffix}"))) {
            Ok(()) => true,
            Err(e) => e.kind() == std::io::ErrorKind::NotFound,
        }
    })
}
