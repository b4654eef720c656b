//! The dataflow runtime with diagnostic services: transport across processes, restarts, the stop
//! ladder and pipeline validation.

use std::time::{Duration, Instant};

use nix::sys::signal::Signal;

use crate::util::{Scratch, alive, pid_of, service, shm_files_of, signal, wait_child};

/// A source of three element types and four shapes, a relay, a sink: three processes.
fn chain(count: u64, interval_ms: u64, relay_restart: &str) -> String {
    format!(
        r#"
[run]
stop_timeout_ms = 1500

[[service]]
name = "source"
kind = "pattern-source"
outputs = ["test/f", "test/u", "test/i"]
dtypes = ["f32", "u8", "i32"]
shapes = [[7], [3, 5, 2], [64, 64, 3], [1, 2, 3, 4, 5, 2]]
count = {count}
interval_ms = {interval_ms}

[[service]]
name = "relay"
kind = "relay"
inputs = ["test/f", "test/u", "test/i"]
outputs = ["relayed/f", "relayed/u", "relayed/i"]
restart = "{relay_restart}"
backoff_ms = 50

[[service]]
name = "sink"
kind = "pattern-sink"
inputs = ["relayed/f", "relayed/u", "relayed/i"]
"#
    )
}

/// Whether the sink has received more than `n` messages on some topic.
fn sink_got(state: &serde_json::Value, n: u64) -> bool {
    state["stats"]["sink"]["inputs"]
        .as_array()
        .is_some_and(|i| i.iter().any(|t| t["count"].as_u64() > Some(n)))
}

/// `mmsim up` of a chain of `count` messages `interval_ms` apart whose relay, killed once the
/// stream flows, waits out a 20 s restart backoff.
fn relay_in_backoff(s: &Scratch, count: u64, interval_ms: u64) -> std::process::Child {
    let text = chain(count, interval_ms, "on-failure").replace("backoff_ms = 50", "backoff_ms = 20000");
    let up = s.up(&s.write("pipeline.toml", &text), &[]);
    // (The source waits for its subscribers before it sends.)
    let state = s.wait_state(Duration::from_secs(30), |st| sink_got(st, 5));
    signal(pid_of(&state, "relay").unwrap(), Signal::SIGKILL);
    s.wait_state(Duration::from_secs(10), |st| service(st, "relay")["state"] == "restarting");
    up
}

#[test]
fn tensors_of_several_shapes_and_dtypes_cross_three_processes_intact() {
    let s = Scratch::new();
    let p = s.write("pipeline.toml", &chain(40, 2, "on-failure"));
    let mut up = s.up(&p, &[]);
    let status = wait_child(&mut up, Duration::from_secs(60), || s.up_log());
    assert!(status.success(), "mmsim up failed:\n{}", s.up_log());

    let report = s.run_json("sink-sink.json");
    for (topic, dtype) in [("relayed/f", "f32"), ("relayed/u", "u8"), ("relayed/i", "i32")] {
        let t = &report["topics"][topic];
        assert_eq!(t["dtype"], dtype, "{topic}");
        assert_eq!(t["received"], 40, "{topic}: {t}");
        assert_eq!(t["intact"], 40, "{topic}: every element matches the pattern");
        assert_eq!(t["corrupt"], 0, "{topic}");
        let ids: Vec<u64> = t["clip_ids"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).collect();
        assert_eq!(ids, (0..40).collect::<Vec<_>>(), "{topic}: clip ids in order");
        assert_eq!(t["shapes"].as_array().unwrap().len(), 4, "{topic}: all four shapes");
        // The source's ingest stamp travelled through the relay to the sink.
        let age = t["max_age_us"].as_f64().unwrap();
        assert!(age > 0.0 && age < 5e6, "{topic}: header timestamps survive the hop (age {age} µs)");
        assert_eq!(t["end_of_stream"], true);
    }
    let state = s.state().unwrap();
    assert_eq!(state["running"], false);
    for name in ["source", "relay", "sink"] {
        assert_eq!(service(&state, name)["state"], "exited", "{name}");
        assert_eq!(service(&state, name)["last_exit"], "exit 0", "{name}");
    }
    // The final statistics are those each service published as it ended: they count every
    // message, and no subscriber was skipped.
    for (name, topic) in [("relay", "test/f"), ("sink", "relayed/i")] {
        let inputs = state["stats"][name]["inputs"].as_array().unwrap_or_else(|| panic!("{name}: {state}"));
        let t = inputs.iter().find(|t| t["topic"] == topic).unwrap();
        assert_eq!(t["count"], 41, "{name} on {topic}: 40 messages and the end of the stream");
    }
    for name in ["source", "relay"] {
        assert_eq!(state["stats"][name]["skipped"], serde_json::json!([]), "{name}");
    }
}

#[test]
fn a_killed_service_is_restarted_and_the_flow_resumes() {
    let s = Scratch::new();
    let p = s.write("pipeline.toml", &chain(300, 10, "on-failure"));
    let mut up = s.up(&p, &[]);
    // Let some clips through, then kill the relay.
    let state = s.wait_state(Duration::from_secs(30), |st| sink_got(st, 20));
    let relay = pid_of(&state, "relay").expect("relay runs");
    signal(relay, Signal::SIGKILL);
    let state = s.wait_state(Duration::from_secs(20), |st| {
        service(st, "relay")["restarts"] == 1 && service(st, "relay")["state"] == "running"
    });
    assert_eq!(service(&state, "relay")["last_exit"], "signal SIGKILL");
    assert!(
        state["cleanups"].as_array().unwrap().iter().any(|c| c == "relay"),
        "the dead relay's resources were removed: {state}"
    );
    let status = wait_child(&mut up, Duration::from_secs(60), || s.up_log());
    assert!(status.success(), "{}", s.up_log());

    let report = s.run_json("sink-sink.json");
    let t = &report["topics"]["relayed/f"];
    let ids: Vec<u64> = t["clip_ids"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).collect();
    assert_eq!(t["corrupt"], 0);
    assert_eq!(ids.last(), Some(&299), "the flow resumed to the end after the restart");
    assert!(ids.windows(2).all(|w| w[0] < w[1]), "clips stay in order across the restart");
    assert_eq!(t["end_of_stream"], true);
}

#[test]
fn with_restart_never_a_killed_service_stays_down_and_the_others_keep_running() {
    let s = Scratch::new();
    // Two chains from one source: `relay` restarts, `fragile` does not.
    let text = chain(250, 10, "on-failure")
        + r#"
[[service]]
name = "fragile"
kind = "relay"
inputs = ["test/u"]
outputs = ["fragile/u"]
restart = "never"

[[service]]
name = "sink2"
kind = "pattern-sink"
inputs = ["fragile/u"]
"#;
    let p = s.write("pipeline.toml", &text);
    let mut up = s.up(&p, &[]);
    let state = s.wait_state(Duration::from_secs(30), |st| {
        pid_of(st, "fragile").is_some() && st["stats"].get("sink2").is_some()
    });
    signal(pid_of(&state, "fragile").unwrap(), Signal::SIGKILL);
    let state = s.wait_state(Duration::from_secs(10), |st| service(st, "fragile")["state"] == "failed");
    assert_eq!(service(&state, "fragile")["restarts"], 0);
    // The first chain finishes the whole stream.
    s.wait_state(Duration::from_secs(60), |st| service(st, "sink")["state"] == "exited");
    let report = s.run_json("sink-sink.json");
    assert_eq!(report["topics"]["relayed/u"]["received"], 250);
    assert_eq!(report["topics"]["relayed/u"]["intact"], 250);
    // sink2's end of stream cannot come: with nothing upstream left, it is asked to finish,
    // and the run ends.
    let status = wait_child(&mut up, Duration::from_secs(20), || s.up_log());
    assert!(!status.success(), "a failed service makes `up` report failure");
    let state = s.state().unwrap();
    assert_eq!(service(&state, "fragile")["state"], "failed");
    assert_eq!(service(&state, "sink2")["state"], "exited");
    assert!(s.up_log().contains("asking it to finish service=sink2"), "{}", s.up_log());
}

#[test]
fn ctrl_c_stops_everything_within_the_ladder_and_leaves_nothing_behind() {
    let s = Scratch::new();
    let p = s.write("pipeline.toml", &chain(100_000, 5, "always"));
    let mut up = s.up(&p, &[]);
    let state = s.wait_state(Duration::from_secs(30), |st| {
        ["source", "relay", "sink"].iter().all(|n| pid_of(st, n).is_some())
            && st["stats"].get("sink").is_some()
    });
    let pids: Vec<i32> = ["source", "relay", "sink"].iter().map(|n| pid_of(&state, n).unwrap()).collect();
    let id = state["run_id"].as_str().unwrap().to_string();
    assert!(!shm_files_of(&id).is_empty(), "the run uses shared memory under its own prefix");

    let sup = state["supervisor_pid"].as_i64().unwrap() as i32;
    let start = Instant::now();
    signal(sup, Signal::SIGINT);
    // Three rungs of 1.5 s at most, plus the supervisor's own cleanup.
    let status = wait_child(&mut up, Duration::from_secs(6), || s.up_log());
    let took = start.elapsed();
    assert!(status.success(), "{}", s.up_log());
    assert!(took < Duration::from_millis(4500 + 1000), "stopping took {took:?}");
    for pid in pids {
        assert!(!alive(pid), "child {pid} is still alive");
    }
    assert_eq!(shm_files_of(&id), Vec::<String>::new(), "no shared-memory file of the run is left");
    let state = s.state().unwrap();
    assert_eq!(state["running"], false);
    for n in ["source", "relay", "sink"] {
        assert_eq!(service(&state, n)["state"], "stopped");
    }
}

/// Runs `mmsim up` on `text` and returns its stderr, asserting it was refused before starting.
fn refused(s: &Scratch, text: &str) -> String {
    let p = s.write("bad.toml", text);
    let out = s.cmd(&["up", p.to_str().unwrap(), "--quiet"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2), "mmsim up must refuse the file");
    assert!(!s.runs().join("latest").exists(), "nothing may start for an invalid pipeline");
    String::from_utf8(out.stderr).unwrap()
}

#[test]
fn every_invalid_pipeline_is_rejected_with_key_line_and_expectation() {
    let s = Scratch::new();
    let good = chain(10, 0, "never");

    let err = refused(&s, &good.replace("backoff_ms = 50", "backof_ms = 50"));
    assert!(
        err.contains("bad.toml:line 20: `service[1].backof_ms`: unknown field `backof_ms`, expected one of"),
        "{err}"
    );

    let err = refused(&s, &good.replace("name = \"sink\"", "name = \"relay\""));
    assert!(err.contains("line 23: `service[2].name`: duplicate service name `relay` (first declared by service[1]); expected names to be unique"), "{err}");

    let err = refused(&s, &good.replace("inputs = [\"relayed/f\",", "inputs = [\"relayed/x\","));
    assert!(
        err.contains("`service[2].inputs[0]`: no enabled service publishes `relayed/x`; expected one of:"),
        "{err}"
    );

    let err = refused(&s, &good.replace("stop_timeout_ms = 1500", "stop_timeout_ms = 0"));
    assert!(err.contains("line 3: `run.stop_timeout_ms`: 0 is out of range; expected 10 to 600000"), "{err}");

    let err = refused(&s, &good.replace("restart = \"never\"", "restart = \"never\"\nmax_restarts = 5000"));
    assert!(err.contains("`service[1].max_restarts`: 5000 is out of range; expected 0 to 1000"), "{err}");

    let err = refused(&s, &good.replace("kind = \"relay\"", "kind = \"relay\"\nnice = -5"));
    assert!(err.contains("`service[1].nice`: -5 is out of range; expected 0 to 19"), "{err}");

    let err =
        refused(&s, &good.replace("kind = \"relay\"", "kind = \"relay\"\nbinary = \"/nonexistent/mmsim\""));
    assert!(
        err.contains(
            "`service[1].binary`: `/nonexistent/mmsim` is not an executable file; expected a built `mmsim`"
        ),
        "{err}"
    );

    let model = r#"
[run]
checkpoint = "ckpt"

[[service]]
name = "source"
kind = "pattern-source"
outputs = ["sensor/emg"]
shapes = [[12, 16]]

[[service]]
name = "encoder-emg"
kind = "encoder"
modality = "emg"
inputs = ["sensor/emg"]
outputs = ["feature/emg"]
"#;
    std::fs::create_dir_all(s.path("ckpt")).unwrap();
    let err = refused(&s, model);
    assert!(err.contains("line 3: `run.checkpoint`: model file `"), "{err}");
    assert!(err.contains("ckpt/encoder_emg.safetensors` (needed by `encoder-emg`) does not exist; expected a checkpoint written by `mmsim train`"), "{err}");

    let err = refused(&s, "[run]\nseed = \"zero\"\n");
    assert!(
        err.contains("line 2: `run.seed`: invalid type: string \"zero\", expected u64"),
        "a type error names its key and line: {err}"
    );
}

/// The niceness of process `pid`, from `/proc/<pid>/stat` (field 19).
fn niceness(pid: i32) -> i64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    // Fields after the command name, which is in parentheses and may hold spaces.
    let rest = &stat[stat.rfind(')').unwrap() + 2..];
    rest.split(' ').nth(16).unwrap().parse().unwrap()
}

#[test]
fn a_service_runs_at_its_niceness() {
    let s = Scratch::new();
    let text = chain(300, 10, "never").replace("kind = \"relay\"", "kind = \"relay\"\nnice = 7");
    let p = s.write("pipeline.toml", &text);
    let mut up = s.up(&p, &[]);
    let state = s.wait_state(Duration::from_secs(30), |st| {
        pid_of(st, "relay").is_some() && pid_of(st, "sink").is_some()
    });
    assert_eq!(niceness(pid_of(&state, "relay").unwrap()), 7);
    assert_eq!(niceness(pid_of(&state, "sink").unwrap()), 0, "the others keep the default");
    let status = wait_child(&mut up, Duration::from_secs(60), || s.up_log());
    assert!(status.success(), "{}", s.up_log());
}

#[test]
fn ps_lists_the_services_of_the_latest_run() {
    let s = Scratch::new();
    let p = s.write("pipeline.toml", &chain(5, 0, "never"));
    let mut up = s.up(&p, &[]);
    wait_child(&mut up, Duration::from_secs(60), || s.up_log());
    let out = s.cmd(&["ps"]).output().unwrap();
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(out.status.success());
    for n in ["source", "relay", "sink"] {
        assert!(
            text.lines().any(|l| l.starts_with(n) && l.contains("exited") && l.contains("exit 0")),
            "{text}"
        );
    }
}

/// A wrapper around `mmsim` that warms up for `secs` first, for a swap that stays under way.
fn slow_mmsim(s: &Scratch, secs: f64) -> String {
    let path = s.write(
        "slow-mmsim",
        &format!("#!/bin/sh\nsleep {secs}\nexec '{}' \"$@\"\n", env!("CARGO_BIN_EXE_mmsim")),
    );
    std::fs::set_permissions(&path, std::os::unix::fs::PermissionsExt::from_mode(0o755)).unwrap();
    format!("binary = \"{}\"", path.display())
}

/// A service asked to stop while it waits for its consumers to start (the start-up handshake)
/// exits as on any stop, rather than being killed at the end of the stop ladder.
#[test]
fn a_service_stopped_during_its_handshake_exits_cleanly() {
    let s = Scratch::new();
    // The source's consumer, the relay, starts 30 s late: the source waits in its handshake.
    let text = chain(1000, 10, "never").replace(
        "name = \"relay\"\nkind = \"relay\"",
        &format!("name = \"relay\"\nkind = \"relay\"\n{}", slow_mmsim(&s, 30.0)),
    );
    let mut up = s.up(&s.write("pipeline.toml", &text), &[]);
    s.wait_state(Duration::from_secs(30), |st| pid_of(st, "source").is_some());
    // (Time to open its ports; a stop before that reaches it as the ladder's SIGTERM.)
    std::thread::sleep(Duration::from_secs(1));
    signal(up.id() as i32, Signal::SIGINT);
    wait_child(&mut up, Duration::from_secs(30), || s.up_log());
    let state = s.state().unwrap();
    assert_eq!(service(&state, "source")["last_exit"], "exit 0", "{}", s.up_log());
}

#[test]
fn a_stop_during_a_swap_cancels_it_and_the_service_stays_stopped() {
    let s = Scratch::new();
    let p = s.write("pipeline.toml", &chain(1000, 10, "on-failure"));
    let mut up = s.up(&p, &[]);
    s.wait_state(Duration::from_secs(30), |st| pid_of(st, "relay").is_some());
    let mut swap = s
        .cmd(&["swap", "relay", "--with", &slow_mmsim(&s, 1.5)])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(400));
    let out = s.cmd(&["stop", "relay"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let status = wait_child(&mut swap, Duration::from_secs(10), || s.up_log());
    let mut said = String::new();
    std::io::Read::read_to_string(&mut swap.stderr.take().unwrap(), &mut said).unwrap();
    assert!(!status.success() && said.contains("cancelled the swap"), "{said}");
    // Long after the replacement would have been ready, the service is still stopped.
    std::thread::sleep(Duration::from_secs(3));
    let state = s.state().unwrap();
    assert_eq!(service(&state, "relay")["state"], "stopped", "{state}");
    assert_eq!(service(&state, "relay")["instance"], "relay", "the replacement never took over");
    signal(up.id() as i32, Signal::SIGINT);
    wait_child(&mut up, Duration::from_secs(30), || s.up_log());
}

/// A swap's replacement is an upstream to wait for: the relay dies (and is not restarted) while
/// its replacement warms up, and the sink is not asked to finish in the meantime.
#[test]
fn a_service_whose_upstream_dies_during_a_swap_waits_for_the_replacement() {
    let s = Scratch::new();
    let text = chain(1000, 10, "never").replace("stop_timeout_ms = 1500", "stop_timeout_ms = 200");
    let mut up = s.up(&s.write("pipeline.toml", &text), &[]);
    let state = s.wait_state(Duration::from_secs(30), |st| sink_got(st, 5));
    let mut swap = s
        .cmd(&["swap", "relay", "--with", &slow_mmsim(&s, 3.0)])
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(300));
    signal(pid_of(&state, "relay").unwrap(), Signal::SIGKILL);
    let status = wait_child(&mut swap, Duration::from_secs(30), || s.up_log());
    let mut said = String::new();
    std::io::Read::read_to_string(&mut swap.stdout.take().unwrap(), &mut said).unwrap();
    assert!(status.success() && said.contains("the process it replaced had already ended"), "{said}");
    // The replacement's messages reach the sink that waited for it.
    let before = s.state().unwrap()["stats"]["sink"]["inputs"][0]["count"].as_u64().unwrap();
    s.wait_state(Duration::from_secs(20), |st| {
        sink_got(st, before + 5) && st["stats"].get("relay@1").is_some()
    });
    assert_eq!(service(&s.state().unwrap(), "sink")["state"], "running");
    assert!(!s.up_log().contains("asking it to finish service=sink"), "{}", s.up_log());
    signal(up.id() as i32, Signal::SIGINT);
    wait_child(&mut up, Duration::from_secs(30), || s.up_log());
}

#[test]
fn a_failed_swap_leaves_the_services_configuration_as_it_was() {
    let s = Scratch::new();
    let p = s.write("pipeline.toml", &chain(1000, 10, "on-failure"));
    let mut up = s.up(&p, &[]);
    s.wait_state(Duration::from_secs(30), |st| pid_of(st, "relay").is_some());
    // The replacement fails before it is ready.
    let out = s.cmd(&["swap", "relay", "--with", "binary = \"/bin/false\""]).output().unwrap();
    let said = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && said.contains("exited before it was ready"), "{said}");
    // The run's pipeline file, which every service reads its configuration from, is as it was.
    let pipeline: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(s.run_dir().join("pipeline.json")).unwrap()).unwrap();
    let relay = pipeline["services"].as_array().unwrap().iter().find(|v| v["name"] == "relay").unwrap();
    assert!(relay["binary"].is_null(), "{relay}");
    // So a restart after a crash runs the relay as configured, and the flow goes on.
    let state = s.state().unwrap();
    signal(pid_of(&state, "relay").unwrap(), Signal::SIGKILL);
    s.wait_state(Duration::from_secs(20), |st| {
        service(st, "relay")["restarts"] == 1
            && st["stats"].get("relay@2").is_some_and(|r| r["inputs"][0]["count"].as_u64() > Some(5))
    });
    signal(up.id() as i32, Signal::SIGINT);
    wait_child(&mut up, Duration::from_secs(30), || s.up_log());
}

#[test]
fn a_service_that_cannot_start_stops_the_ones_started_before_it() {
    let s = Scratch::new();
    // Executable, so validation accepts it, but the kernel cannot run it.
    let broken = s.write("broken", "#!/nonexistent/interpreter\n");
    std::fs::set_permissions(&broken, std::os::unix::fs::PermissionsExt::from_mode(0o755)).unwrap();
    let text = chain(1000, 10, "on-failure").replace(
        "name = \"sink\"\nkind = \"pattern-sink\"",
        &format!("name = \"sink\"\nkind = \"pattern-sink\"\nbinary = \"{}\"", broken.display()),
    );
    let p = s.write("pipeline.toml", &text);
    let mut up = s.up(&p, &[]);
    let status = wait_child(&mut up, Duration::from_secs(30), || s.up_log());
    assert!(!status.success());
    assert!(s.up_log().contains("cannot start service `sink`"), "{}", s.up_log());
    // The source and the relay it had started are gone with it.
    let run_dir = s.runs().display().to_string();
    let left = std::process::Command::new("pgrep").args(["-f", &run_dir]).output().unwrap();
    assert!(left.stdout.is_empty(), "processes left: {}", String::from_utf8_lossy(&left.stdout));
}

#[test]
fn a_service_waiting_to_restart_when_the_run_stops_is_reported_failed() {
    let s = Scratch::new();
    let mut up = relay_in_backoff(&s, 1000, 10);
    signal(up.id() as i32, Signal::SIGINT);
    let status = wait_child(&mut up, Duration::from_secs(30), || s.up_log());
    let state = s.state().unwrap();
    assert_eq!(service(&state, "relay")["state"], "failed", "{state}");
    assert!(!status.success(), "a crash the run never recovered from fails it");
}

#[test]
fn a_service_waiting_to_restart_is_not_restarted_once_its_upstream_has_ended() {
    let s = Scratch::new();
    // The source streams for about 5 s, ending well before the relay's backoff.
    let mut up = relay_in_backoff(&s, 100, 50);
    let status = wait_child(&mut up, Duration::from_secs(60), || s.up_log());
    let state = s.state().unwrap();
    assert_eq!(service(&state, "source")["state"], "exited", "{state}");
    assert_eq!(service(&state, "relay")["state"], "failed", "{state}");
    assert_eq!(service(&state, "relay")["restarts"], 0, "{state}");
    assert!(s.up_log().contains("not restarted: every service it reads from has ended"), "{}", s.up_log());
    assert!(!status.success(), "the relay's crash fails the run");
}

#[test]
fn doctor_fix_removes_what_a_crashed_run_left_but_not_what_a_live_run_uses() {
    let s = Scratch::new();
    let p = s.write("pipeline.toml", &chain(100_000, 10, "on-failure"));
    let mut up = s.up(&p, &[]);
    let state = s.wait_state(Duration::from_secs(30), |st| st["stats"].get("sink").is_some());
    let live = shm_files_of(state["run_id"].as_str().unwrap());
    assert!(!live.is_empty(), "the running pipeline has shared memory");
    // What a crashed run left: a file no process maps, of a run whose directory is gone.
    let crashed = format!("/dev/shm/mm{:08x}_left_by_a_crash", std::process::id() | 0x8000_0000);
    std::fs::write(&crashed, b"").unwrap();
    // A doctor of another run base does not know the live run; it must still leave it alone.
    let other = Scratch::new();
    let out = other.cmd(&["doctor", p.to_str().unwrap(), "--fix"]).output().unwrap();
    let said = String::from_utf8_lossy(&out.stdout);
    assert!(!std::path::Path::new(&crashed).exists(), "{said}");
    for f in &live {
        assert!(
            std::path::Path::new("/dev/shm").join(f).exists(),
            "`{f}` of the live run was removed:\n{said}"
        );
    }
    assert!(said.contains("a live process uses"), "{said}");
    signal(up.id() as i32, Signal::SIGINT);
    assert!(wait_child(&mut up, Duration::from_secs(30), || s.up_log()).success(), "{}", s.up_log());
}
