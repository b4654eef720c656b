//! The `tiny` preset trained on clips made up for the purpose: it overfits one clip
//! ([`capacity`]) and it reads the sensors where the frames cannot say what comes
//! ([`conditioning`]).
//!
//! burn's CPU backend draws parameters and dropout masks from one process-wide generator, so
//! seeding it makes a run reproducible only where no other training draws from it at the same
//! time. Each test therefore trains in a process of its own ([`in_own_process`]), and they run
//! side by side on the machine's cores. The overfitting run, the longest, sorts first (libtest
//! starts tests in name order: `capacity` before `conditioning`), so that it shares the cores
//! with the two shorter ones instead of running alone after them.

mod capacity;
mod conditioning;

use std::process::Command;

type B = burn::backend::Flex;
type AB = burn::backend::Autodiff<B>;

/// Set in the process a test re-runs itself in.
const CHILD: &str = "MMSIM_TRAINING_CHILD";

/// In the test process: runs the test `module::name` (`module` as `module_path!()` gives it)
/// alone in a new process of this binary, fails if it fails, and returns true. In that new
/// process: returns false, so the test's body runs there.
fn in_own_process(module: &str, name: &str) -> bool {
    if std::env::var_os(CHILD).is_some() {
        return false;
    }
    // libtest names a test by its path inside the crate, without the crate's name.
    let test = match module.split_once("::") {
        Some((_, inner)) => format!("{inner}::{name}"),
        None => name.to_string(),
    };
    let exe = std::env::current_exe().expect("the test binary's path");
    let out = Command::new(exe)
        .args([test.as_str(), "--exact", "--nocapture", "--test-threads", "1"])
        .env(CHILD, "1")
        .output()
        .expect("the test binary runs");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success() && text.contains("1 passed"), "`{test}` in its own process:\n{text}");
    eprint!("{text}");
    true
}
