//! `cargo xtask slurm-check`: the Slurm templates of `deploy/slurm` on a real scheduler.
//!
//! Starts a single-node Slurm on this machine (Debian's slurm-wlm and munge; everything
//! on loopback, every file under one temp folder; as root, as ../shared/notes/
//! single-node-slurm.md found to work), renders a 24-view scene along a path, plans it in
//! chunks of 8, submits it with `deploy/slurm/submit.sh` (an array job, then the fuse job
//! with `--dependency=afterok`), waits, and compares every output file byte for byte with
//! a single-process `s2smvs reconstruct` of the same scene (the wall-clock fields of
//! report.json and of the chunks' markers dropped). Stops what it started, whatever
//! happens; `--keep` keeps the temp folder for a look.

use s2smvs_scene::{render_along_path, write_scene, SceneSpec};
use serde_json::Value;
use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const SCENE: SceneSpec = SceneSpec::demo(24, 112, 84, 11);
const PER_CHUNK: &str = "8";
const CTLD_PORT: u16 = 16817;
const SLURMD_PORT: u16 = 16818;
const TOOLS: [&str; 9] =
    ["munged", "munge", "unmunge", "slurmctld", "slurmd", "sbatch", "sinfo", "squeue", "scontrol"];

pub fn run(args: &[String]) -> Result<(), String> {
    let keep = args.iter().any(|a| a == "--keep");
    if let Some(missing) = TOOLS.iter().find(|t| which(t).is_none()) {
        return Err(format!(
            "slurm-check: {missing} is not installed; as root: apt-get install -y slurm-wlm munge"
        ));
    }
    if !is_root() {
        return Err("slurm-check: slurmd and munged are started as root here; run it as root".into());
    }
    let root = std::env::temp_dir().join(format!("s2smvs-slurm-check-{}", std::process::id()));
    fs::create_dir_all(&root).map_err(|e| format!("{}: {e}", root.display()))?;
    let binary = build_tool()?;
    let mut cluster = Cluster { root: root.clone(), children: Vec::new(), munged_pid: None };
    let result = check(&mut cluster, &binary);
    cluster.stop();
    if keep {
        println!("slurm-check: kept {}", root.display());
    } else {
        let _ = fs::remove_dir_all(&root);
    }
    result
}

fn check(cluster: &mut Cluster, binary: &Path) -> Result<(), String> {
    let start = Instant::now();
    let conf = cluster.start()?;
    println!(
        "slurm-check: single-node Slurm up in {:.1} s ({})",
        start.elapsed().as_secs_f64(),
        conf.display()
    );

    let root = cluster.root.clone();
    let scene = root.join("scene");
    write_scene(&render_along_path(&SCENE), &scene).map_err(|e| e.to_string())?;
    let input = |out: &Path| {
        let mut a: Vec<String> = vec!["--colmap".into(), show(&scene.join("sparse")), "--images".into()];
        a.extend([show(&scene.join("images")), "--out".into(), show(out), "--views-per-chunk".into()]);
        a.push(PER_CHUNK.into());
        a
    };
    let single = root.join("single");
    let t = Instant::now();
    output(Command::new(binary).arg("reconstruct").args(input(&single)))?;
    println!("slurm-check: single-process run in {:.1} s", t.elapsed().as_secs_f64());
    let dist = root.join("dist");
    output(Command::new(binary).arg("plan").args(input(&dist)))?;

    let logs = root.join("logs");
    fs::create_dir_all(&logs).map_err(|e| e.to_string())?;
    let submit = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/slurm/submit.sh");
    let t = Instant::now();
    // The templates ask for 4 and 8 cores a task; this node may have 2.
    let printed = output(
        Command::new("bash")
            .arg(&submit)
            .arg(dist.join("plan.json"))
            .arg("--cpus-per-task=1")
            .env("SLURM_CONF", &conf)
            .env("S2SMVS", binary)
            .env("S2SMVS_GPUS_PER_TASK", "0")
            .env("S2SMVS_LOGS", &logs),
    )?;
    println!("slurm-check: submitted: {}", printed.trim());
    let fields: BTreeMap<&str, &str> = printed.split_whitespace().filter_map(|f| f.split_once('=')).collect();
    let fuse = fields.get("fuse").ok_or("submit.sh printed no fuse job")?.to_string();
    let array = fields.get("arrays").ok_or("submit.sh printed no array job")?.to_string();
    let chunks: usize = fields.get("chunks").and_then(|c| c.parse().ok()).ok_or("no chunk count")?;
    wait_for(&conf, &fuse, Duration::from_secs(900))?;
    println!(
        "slurm-check: {chunks} chunk tasks and the fuse job finished in {:.1} s",
        t.elapsed().as_secs_f64()
    );
    for task in 0..chunks {
        let state = job_state(&conf, &format!("{array}_{task}"))?;
        if state != "COMPLETED" {
            return Err(format!("array task {array}_{task} is {state}; logs in {}", logs.display()));
        }
    }
    let state = job_state(&conf, &fuse)?;
    if state != "COMPLETED" {
        return Err(format!("the fuse job {fuse} is {state}; logs in {}", logs.display()));
    }

    let (a, b) = (files(&single)?, files(&dist)?);
    let names = |m: &BTreeMap<PathBuf, Vec<u8>>| m.keys().cloned().collect::<Vec<_>>();
    if names(&a) != names(&b) {
        return Err(format!("the runs wrote different files: {:?} vs {:?}", names(&a), names(&b)));
    }
    let differ: Vec<&PathBuf> = a.iter().filter(|(p, bytes)| b[*p] != **bytes).map(|(p, _)| p).collect();
    if !differ.is_empty() {
        return Err(format!("files differ between the single-process and the Slurm run: {differ:?}"));
    }
    let bytes: usize = a.values().map(Vec::len).sum();
    println!(
        "slurm-check: OK: {} files ({:.1} MB) identical byte for byte (timings dropped from {} markers); {chunks} chunks of {PER_CHUNK}, 24 views",
        a.len(),
        bytes as f64 / 1e6,
        a.keys().filter(|p| is_marker(p)).count()
    );
    Ok(())
}

/// The daemons this check started, stopped in reverse order.
struct Cluster {
    root: PathBuf,
    children: Vec<(&'static str, Child)>,
    munged_pid: Option<u32>,
}

impl Cluster {
    /// Starts munged, slurmctld and slurmd; returns the slurm.conf path once the node is idle.
    fn start(&mut self) -> Result<PathBuf, String> {
        let munge = self.root.join("munge");
        let slurm = self.root.join("slurm");
        for dir in [&munge, &slurm.join("state"), &slurm.join("spool")] {
            fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        }
        // munged wants its key readable by its user only, and its socket folder open to all.
        let key = munge.join("munge.key");
        let mut random = vec![0u8; 1024];
        fs::File::open("/dev/urandom")
            .and_then(|mut f| std::io::Read::read_exact(&mut f, &mut random))
            .map_err(|e| format!("/dev/urandom: {e}"))?;
        fs::write(&key, &random).map_err(|e| e.to_string())?;
        output(Command::new("chown").args(["-R", "munge:munge"]).arg(&munge))?;
        output(Command::new("chmod").arg("0755").arg(&munge))?;
        output(Command::new("chmod").arg("0400").arg(&key))?;
        let socket = munge.join("munge.socket");
        let pid_file = munge.join("munged.pid");
        output(
            Command::new("runuser")
                .args(["-u", "munge", "--", "munged"])
                .arg(format!("--key-file={}", key.display()))
                .arg(format!("--socket={}", socket.display()))
                .arg(format!("--pid-file={}", pid_file.display()))
                .arg(format!("--log-file={}", munge.join("munged.log").display()))
                .arg(format!("--seed-file={}", munge.join("munged.seed").display())),
        )?;
        self.munged_pid = fs::read_to_string(&pid_file).ok().and_then(|p| p.trim().parse().ok());
        if self.munged_pid.is_none() {
            return Err(format!("munged wrote no pid file {}", pid_file.display()));
        }
        let credential =
            output(Command::new("munge").arg("-n").arg(format!("--socket={}", socket.display())))?;
        let mut unmunge = Command::new("unmunge")
            .arg(format!("--socket={}", socket.display()))
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .spawn()
            .map_err(|e| e.to_string())?;
        std::io::Write::write_all(unmunge.stdin.as_mut().unwrap(), credential.as_bytes())
            .map_err(|e| e.to_string())?;
        drop(unmunge.stdin.take());
        if !unmunge.wait().map_err(|e| e.to_string())?.success() {
            return Err("munge -n | unmunge failed: munged does not answer".into());
        }

        let host = output(Command::new("hostname").arg("-s"))?.trim().to_string();
        let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
        let memory_mib = fs::read_to_string("/proc/meminfo")
            .ok()
            .and_then(|m| m.lines().next()?.split_whitespace().nth(1)?.parse::<u64>().ok())
            .map_or(1024, |kib| kib / 1024 / 2);
        let conf = slurm.join("slurm.conf");
        let s = |name: &str| slurm.join(name).display().to_string();
        let text = format!(
            "ClusterName=s2smvscheck\nSlurmctldHost={host}(127.0.0.1)\nSlurmctldPort={CTLD_PORT}\n\
             SlurmdPort={SLURMD_PORT}\nSlurmUser=root\nAuthType=auth/munge\nCredType=cred/munge\n\
             AuthInfo=socket={socket}\nStateSaveLocation={state}\nSlurmdSpoolDir={spool}\n\
             SlurmctldPidFile={ctld_pid}\nSlurmdPidFile={slurmd_pid}\nSlurmctldLogFile={ctld_log}\n\
             SlurmdLogFile={slurmd_log}\nProctrackType=proctrack/linuxproc\nTaskPlugin=task/none\n\
             JobAcctGatherType=jobacct_gather/none\nAccountingStorageType=accounting_storage/none\n\
             SelectType=select/cons_tres\nSelectTypeParameters=CR_Core\nReturnToService=2\nMpiDefault=none\n\
             NodeName={host} NodeAddr=127.0.0.1 CPUs={cpus} RealMemory={memory_mib} State=UNKNOWN\n\
             PartitionName=check Nodes={host} Default=YES MaxTime=INFINITE State=UP\n",
            socket = socket.display(),
            state = s("state"),
            spool = s("spool"),
            ctld_pid = s("slurmctld.pid"),
            slurmd_pid = s("slurmd.pid"),
            ctld_log = s("slurmctld.log"),
            slurmd_log = s("slurmd.log"),
        );
        fs::write(&conf, text).map_err(|e| e.to_string())?;
        for (name, args) in [("slurmctld", vec!["-D", "-i"]), ("slurmd", vec!["-D", "-N", host.as_str()])] {
            let child = Command::new(name)
                .args(&args)
                .arg("-f")
                .arg(&conf)
                .env("SLURM_CONF", &conf)
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .map_err(|e| format!("starting {name}: {e}"))?;
            self.children.push((name, child));
            if name == "slurmctld" {
                std::thread::sleep(Duration::from_millis(500));
            }
        }
        let deadline = Instant::now() + Duration::from_secs(60);
        loop {
            let state = output(Command::new("sinfo").args(["-h", "-o", "%t"]).env("SLURM_CONF", &conf));
            if matches!(&state, Ok(s) if s.trim() == "idle") {
                return Ok(conf);
            }
            if Instant::now() > deadline {
                return Err(format!(
                    "the node is not idle after 60 s (sinfo: {state:?}); logs in {}",
                    slurm.display()
                ));
            }
            std::thread::sleep(Duration::from_millis(500));
        }
    }

    fn stop(&mut self) {
        for (name, child) in self.children.iter_mut().rev() {
            terminate(child.id());
            let deadline = Instant::now() + Duration::from_secs(10);
            while matches!(child.try_wait(), Ok(None)) && Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(100));
            }
            if matches!(child.try_wait(), Ok(None)) {
                let _ = child.kill();
            }
            let _ = child.wait();
            println!("slurm-check: stopped {name}");
        }
        self.children.clear();
        if let Some(pid) = self.munged_pid.take() {
            terminate(pid);
            println!("slurm-check: stopped munged");
        }
    }
}

fn terminate(pid: u32) {
    let _ = Command::new("kill").arg("-TERM").arg(pid.to_string()).status();
}

/// Polls until `job` has left the queue (or `limit` passes).
fn wait_for(conf: &Path, job: &str, limit: Duration) -> Result<(), String> {
    let deadline = Instant::now() + limit;
    loop {
        let state = job_state(conf, job)?;
        if !["PENDING", "RUNNING", "CONFIGURING", "COMPLETING"].contains(&state.as_str()) {
            return Ok(());
        }
        // Pending for a reason that no wait resolves (a request beyond the node, say).
        let queue = output(Command::new("squeue").args(["-h", "-o", "%i %r"]).env("SLURM_CONF", conf))?;
        let waiting = ["None", "Dependency", "Resources", "Priority", "BeginTime"];
        let stuck =
            queue.lines().find(|l| l.split_whitespace().nth(1).is_some_and(|r| !waiting.contains(&r)));
        if let Some(stuck) = stuck {
            return Err(format!("a job can never start: {stuck} (squeue: job id, reason)"));
        }
        if Instant::now() > deadline {
            return Err(format!("job {job} still {state} after {} s", limit.as_secs()));
        }
        std::thread::sleep(Duration::from_secs(1));
    }
}

/// `JobState` of a job (or array task `ID_K`) from `scontrol show job`.
fn job_state(conf: &Path, job: &str) -> Result<String, String> {
    let text = output(Command::new("scontrol").args(["show", "job", job]).env("SLURM_CONF", conf))?;
    text.split_whitespace()
        .find_map(|f| f.strip_prefix("JobState="))
        .map(String::from)
        .ok_or_else(|| format!("scontrol show job {job}: no JobState in {text:?}"))
}

fn is_marker(path: &Path) -> bool {
    path == Path::new("report.json") || path.starts_with("chunks")
}

/// Every file under `dir` with its bytes, the markers' wall-clock fields dropped.
fn files(dir: &Path) -> Result<BTreeMap<PathBuf, Vec<u8>>, String> {
    fn walk(root: &Path, dir: &Path, out: &mut BTreeMap<PathBuf, Vec<u8>>) -> Result<(), String> {
        for entry in fs::read_dir(dir).map_err(|e| format!("{}: {e}", dir.display()))? {
            let path = entry.map_err(|e| e.to_string())?.path();
            if path.is_dir() {
                walk(root, &path, out)?;
                continue;
            }
            let relative = path.strip_prefix(root).unwrap().to_path_buf();
            let mut bytes = fs::read(&path).map_err(|e| format!("{}: {e}", path.display()))?;
            if is_marker(&relative) {
                let mut value: Value = serde_json::from_slice(&bytes).map_err(|e| e.to_string())?;
                drop_costs(&mut value);
                bytes = serde_json::to_vec(&value).unwrap();
            }
            out.insert(relative, bytes);
        }
        Ok(())
    }
    let mut out = BTreeMap::new();
    walk(dir, dir, &mut out)?;
    Ok(out)
}

/// What `tool::report` says differs between identical runs: `timings`, `stages`, `*_seconds`.
fn drop_costs(value: &mut Value) {
    match value {
        Value::Object(map) => {
            map.retain(|k, _| k != "timings" && k != "stages" && !k.ends_with("_seconds"));
            map.values_mut().for_each(drop_costs);
        }
        Value::Array(items) => items.iter_mut().for_each(drop_costs),
        _ => {}
    }
}

/// Builds the `s2smvs` binary next to this xtask's and returns its path.
fn build_tool() -> Result<PathBuf, String> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    output(Command::new(cargo).args(["build", "--release", "-p", "s2smvs", "--bin", "s2smvs"]))?;
    let exe = std::env::current_exe().map_err(|e| e.to_string())?;
    let binary = exe.with_file_name("s2smvs");
    binary.is_file().then_some(binary.clone()).ok_or_else(|| format!("{} was not built", binary.display()))
}

/// Runs `command`; its stdout, or an error with its stderr.
fn output(command: &mut Command) -> Result<String, String> {
    let output = command.output().map_err(|e| format!("{command:?}: {e}"))?;
    if !output.status.success() {
        return Err(format!(
            "{command:?} failed ({}): {}",
            output.status,
            String::from_utf8_lossy(&output.stderr)
        ));
    }
    Ok(String::from_utf8_lossy(&output.stdout).into_owned())
}

fn which(tool: &str) -> Option<PathBuf> {
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path)
        .chain(["/usr/sbin".into(), "/sbin".into()])
        .map(|d| d.join(tool))
        .find(|p| p.is_file())
}

fn is_root() -> bool {
    output(Command::new("id").arg("-u")).is_ok_and(|u| u.trim() == "0")
}

fn show(path: &Path) -> String {
    path.display().to_string()
}
