//! Clean-up of an iceoryx2 domain's shared-memory files (the launcher's and the tests').

use iceoryx2::node::Node;
use iceoryx2::prelude::*;

use crate::channel::iceoryx_config;

/// Where iceoryx2 keeps the shared memory of a domain (its file prefix).
const SHM_DIR: &str = "/dev/shm";

/// Removes the `global_mgmt` file of the iceoryx2 domain `prefix` (iceoryx2
/// itself never does) when no node of the domain is left, alive or dead;
/// returns whether it did. The caller has dropped its own nodes. iceoryx2's
/// default prefix is shared by every program on the machine and never
/// touched; nor is an empty one.
pub fn remove_domain_if_unused(prefix: &str) -> bool {
    if prefix.is_empty() || prefix == "iox2_" {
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
