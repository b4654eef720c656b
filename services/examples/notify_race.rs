//! Does an iceoryx2 notifier reach a listener that joins while it is notifying?
//!
//! Each round, four threads (each its own node, as services are) create a listener on one
//! event service, at staggered times within 2 ms, while the main thread notifies in a loop. As
//! soon as all four are listed, one more notification counts how many it reached; a shortfall is
//! then checked again 50 ms later. mmsim's `serve` loop exists in its present form because of
//! what this prints (docs/BENCHMARKS.md, "A deaf scorer").
//!
//!   cargo run -p services --example notify_race -- [ROUNDS]

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::event::PortFactory as EventService;
use services::run_dir::RunDir;

const LISTENERS: usize = 4;

fn open(node: &Node<ipc::Service>) -> EventService<ipc::Service> {
    node.service_builder(&ServiceName::new("race").expect("valid"))
        .event()
        .max_listeners(LISTENERS + 1)
        .open_or_create()
        .expect("event service")
}

fn main() {
    let rounds: usize = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(600);
    let (mut short, mut still_short) = (0, 0);
    for round in 0..rounds {
        let base = tempfile::tempdir().expect("temp dir");
        let cfg = RunDir::create(base.path()).expect("run dir").iceoryx_config().expect("config");
        let node = NodeBuilder::new().config(&cfg).create::<ipc::Service>().expect("node");
        let event = open(&node);
        let notifier = event.notifier_builder().create().expect("notifier");
        let done = Arc::new(AtomicBool::new(false));
        let threads: Vec<_> = (0..LISTENERS)
            .map(|k| {
                let (cfg, done) = (cfg.clone(), done.clone());
                std::thread::spawn(move || {
                    std::thread::sleep(Duration::from_micros(((round * 131 + k * 977) % 2000) as u64));
                    let node = NodeBuilder::new().config(&cfg).create::<ipc::Service>().expect("node");
                    let event = open(&node);
                    let _listener = event.listener_builder().create().expect("listener");
                    while !done.load(Ordering::Relaxed) {
                        std::thread::sleep(Duration::from_millis(1));
                    }
                })
            })
            .collect();
        let start = Instant::now();
        while event.dynamic_config().number_of_listeners() < LISTENERS
            && start.elapsed() < Duration::from_secs(5)
        {
            notifier.notify().expect("notify");
        }
        let reached = notifier.notify().expect("notify");
        if reached < LISTENERS {
            short += 1;
            std::thread::sleep(Duration::from_millis(50));
            if notifier.notify().expect("notify") < LISTENERS {
                still_short += 1;
            }
        }
        done.store(true, Ordering::Relaxed);
        threads.into_iter().for_each(|t| t.join().expect("listener thread"));
    }
    println!(
        "{rounds} rounds of {LISTENERS} listeners joining: {short} had one the notifier did not reach \
         once all were listed; {still_short} still had one 50 ms later"
    );
}
