//! The command line, parsed by hand.
//!
//! `s2smvs COMMAND [FLAGS]`. Each command declares its flags once, in a table from which
//! both the parser and its `--help` text come. Flags take a fixed number of values
//! (`--size 476x644`, `--depth-range 0.5 20`; a single value may also be given as
//! `--size=476x644`). Unknown flags, positional arguments, repeated flags and missing or
//! malformed values are usage errors that name the flag; `--help` (or `-h`) anywhere
//! after the command prints that command's help instead of running it.

use super::chunk::ChunkArgs;
use super::demo::{DemoArgs, DEFAULT_OUT};
use super::eval::EvalArgs;
use super::fuse::FuseArgs;
use super::reconstruct::{Input, ReconstructArgs, DEFAULT_VIEWS_PER_CHUNK};
use super::ToolError;
use s2smvs_geometry::DepthRange;
use std::path::PathBuf;
use std::str::FromStr;

/// What the binary is asked to do.
#[derive(Debug, Clone, PartialEq)]
pub enum Command {
    /// Print this text (to stdout) and succeed.
    Help(String),
    Version,
    Demo(DemoArgs),
    Reconstruct(ReconstructArgs),
    /// `plan`: the same arguments as `reconstruct`.
    Plan(ReconstructArgs),
    /// `reconstruct --plan FILE --chunk K`.
    Chunk(ChunkArgs),
    Fuse(FuseArgs),
    Eval(EvalArgs),
}

struct Flag {
    name: &'static str,
    /// Metavariables of its values; empty for a switch.
    values: &'static [&'static str],
    help: &'static str,
}

struct CommandSpec {
    name: &'static str,
    summary: &'static str,
    usage: &'static str,
    flags: &'static [Flag],
    /// The metavariable of its one positional argument, if it takes one.
    positional: Option<&'static str>,
}

const fn flag(name: &'static str, values: &'static [&'static str], help: &'static str) -> Flag {
    Flag { name, values, help }
}

const DEMO: CommandSpec = CommandSpec {
    name: "demo",
    summary: "render the built-in synthetic scene, reconstruct it and score the result against its \
              ground truth (MODEL.md §7)",
    usage: "s2smvs demo [--out DIR] [--size HxW] [--views N]",
    flags: &[
        flag(
            "--out",
            &["DIR"],
            "folder for scene/ and reconstruction/ (default ./s2smvs-demo); an earlier demo's folder is \
             written over, any other non-empty folder is refused",
        ),
        flag("--size", &["HxW"], "processing size, multiples of 28 (default: the scene's 476x644)"),
        flag("--views", &["N"], "views in the synthetic scene (default 8; more than 8 makes several chunks)"),
    ],
    positional: None,
};

/// The inputs and options of a run, shared by `reconstruct` and `plan`.
const RUN_FLAGS: [Flag; 10] = [
    flag("--colmap", &["SPARSE_DIR"], "COLMAP sparse model (cameras, images, points3D as .bin or .txt)"),
    flag("--images", &["IMAGE_DIR"], "folder the model's image names are relative to"),
    flag("--cameras", &["FILE.json"], "camera JSON file instead of a COLMAP model (paths relative to it)"),
    flag("--out", &["DIR"], "output folder (required); refused if not empty, unless --overwrite"),
    flag("--views-per-chunk", &["N"], "views reconstructed together (default 8, at least 2)"),
    flag(
        "--size",
        &["HxW"],
        "processing size, multiples of 28 (default: the size --weights were trained at if the \
         file says, else the first image's aspect at about 476x644, never larger than the image)",
    ),
    flag(
        "--depth-range",
        &["MIN", "MAX"],
        "depth range in the model's units for every chunk (default: from the sparse points the \
         chunk's views see, else from the camera baselines, MODEL.md §1)",
    ),
    flag(
        "--weights",
        &["FILE"],
        "S2S-MVS weights (safetensors, MODEL.md §6): run the network instead of the classical mode",
    ),
    flag(
        "--overwrite",
        &[],
        "write into a non-empty --out, replacing files of the same names; its report.json is removed \
         first, so an interrupted run never looks complete",
    ),
    flag("--no-colmap", &[], "do not write the COLMAP dense workspace colmap/"),
];

const RECONSTRUCT_FLAGS: [Flag; 12] = {
    let [a, b, c, d, e, f, g, h, i, j] = RUN_FLAGS;
    [
        a,
        b,
        c,
        d,
        e,
        f,
        g,
        h,
        i,
        j,
        flag(
            "--plan",
            &["DIR/plan.json"],
            "run one chunk of a plan made by `s2smvs plan` into its folder, instead of a whole run \
             (with --chunk; no other flag)",
        ),
        flag(
            "--chunk",
            &["K"],
            "the chunk to run, 0 to the plan's chunk_count - 1; a chunk already complete is left as it is",
        ),
    ]
};

const RECONSTRUCT: CommandSpec = CommandSpec {
    name: "reconstruct",
    summary: "dense depth, confidence and a fused point cloud for every image of a calibrated image set",
    usage: "s2smvs reconstruct (--colmap SPARSE_DIR --images IMAGE_DIR | --cameras FILE.json) --out DIR \
            [options]\n       s2smvs reconstruct --plan DIR/plan.json --chunk K",
    flags: &RECONSTRUCT_FLAGS,
    positional: None,
};

const PLAN: CommandSpec = CommandSpec {
    name: "plan",
    summary: "check every input as reconstruct does and write DIR/plan.json (its chunks, for \
              `reconstruct --plan` on many machines, then `fuse`), nothing else",
    usage: "s2smvs plan (--colmap SPARSE_DIR --images IMAGE_DIR | --cameras FILE.json) --out DIR [options]",
    flags: &RUN_FLAGS,
    positional: None,
};

const FUSE: CommandSpec = CommandSpec {
    name: "fuse",
    summary: "fuse the finished chunks of DIR/plan.json into points.ply and write report.json; \
              refuses, by name, chunks that are missing or incomplete",
    usage: "s2smvs fuse DIR",
    flags: &[],
    positional: Some("DIR"),
};

const EVAL: CommandSpec = CommandSpec {
    name: "eval",
    summary: "score a reconstruction against a synthetic scene's ground truth (MODEL.md §7: AUC@0.05, \
              AUC@0.10, coverage, AbsRel, inlier ratio < 1.03)",
    usage: "s2smvs eval --pred DIR --gt SCENE_DIR [--json FILE]",
    flags: &[
        flag("--pred", &["DIR"], "a reconstruction's output folder (reads depth/S.npy)"),
        flag("--gt", &["SCENE_DIR"], "the scene folder (sparse/, images/, gt/S.npy)"),
        flag("--json", &["FILE"], "where to write the scores (default DIR/eval.json)"),
    ],
    positional: None,
};

const COMMANDS: [&CommandSpec; 5] = [&DEMO, &RECONSTRUCT, &PLAN, &FUSE, &EVAL];

fn is_help(token: &str) -> bool {
    token == "--help" || token == "-h"
}

/// The top-level help.
pub fn main_help() -> String {
    let mut text = String::from(
        "s2smvs: multi-view stereo on the GPU (S2S-MVS, weight-free classical mode)\n\n\
         Usage: s2smvs COMMAND [FLAGS]\n\nCommands:\n",
    );
    for spec in COMMANDS {
        text.push_str(&format!("  {:<13}{}\n", spec.name, spec.summary));
    }
    text.push_str(
        "\nRun `s2smvs COMMAND --help` for a command's flags. `s2smvs --version` prints the version.\n\
         Exit status: 0 on success, 2 for a wrong command line, 1 for any other error.\n",
    );
    text
}

/// Width of the flag column and of the whole help text.
const FLAG_COLUMN: usize = 30;
const HELP_WIDTH: usize = 100;

/// `text` in lines of at most `width` characters (longer words stay whole).
fn wrap(text: &str, width: usize) -> Vec<String> {
    let mut lines: Vec<String> = Vec::new();
    for word in text.split_whitespace() {
        match lines.last_mut() {
            Some(line) if line.chars().count() + 1 + word.chars().count() <= width => {
                line.push(' ');
                line.push_str(word);
            }
            _ => lines.push(word.to_string()),
        }
    }
    lines
}

fn command_help(spec: &CommandSpec) -> String {
    let mut text = format!("s2smvs {}: {}\n\nUsage: {}\n\nFlags:\n", spec.name, spec.summary, spec.usage);
    let help = flag("--help", &[], "print this help");
    for f in spec.flags.iter().chain([&help]) {
        let left = std::iter::once(f.name).chain(f.values.iter().copied()).collect::<Vec<_>>().join(" ");
        let indent = FLAG_COLUMN - 2;
        for (i, line) in wrap(f.help, HELP_WIDTH - FLAG_COLUMN).iter().enumerate() {
            let left = if i == 0 { left.as_str() } else { "" };
            text.push_str(&format!("  {left:<indent$}{line}\n"));
        }
    }
    text
}

/// The flags given to one command: name → values, in the order given.
struct Given {
    command: &'static str,
    values: Vec<(&'static str, Vec<String>)>,
    positional: Option<String>,
}

impl Given {
    fn parse(spec: &CommandSpec, tokens: &[String]) -> Result<Given, ToolError> {
        let usage = |m: String| ToolError::Usage(format!("s2smvs {}: {m}", spec.name));
        let mut values: Vec<(&'static str, Vec<String>)> = Vec::new();
        let mut positional = None;
        let mut rest = tokens.iter();
        while let Some(token) = rest.next() {
            if !token.starts_with("--") {
                match spec.positional {
                    Some(_) if positional.is_none() => {
                        positional = Some(token.clone());
                        continue;
                    }
                    _ => return Err(usage(format!("unexpected argument {token:?} (flags start with --)"))),
                }
            }
            let (name, inline) = match token.split_once('=') {
                Some((name, value)) => (name, Some(value.to_string())),
                None => (token.as_str(), None),
            };
            let f = spec
                .flags
                .iter()
                .find(|f| f.name == name)
                .ok_or_else(|| usage(format!("unknown flag {name} (see s2smvs {} --help)", spec.name)))?;
            if values.iter().any(|(n, _)| *n == f.name) {
                return Err(usage(format!("{name} is given more than once")));
            }
            let expected = f.values.join(" ");
            let got: Vec<String> = match (inline, f.values.len()) {
                (Some(_), 0) => return Err(usage(format!("{name} takes no value"))),
                (Some(value), 1) => vec![value],
                (Some(_), _) => return Err(usage(format!("{name} takes {expected}, separated by spaces"))),
                (None, n) => {
                    let got: Vec<String> =
                        rest.clone().take(n).take_while(|v| !v.starts_with("--")).cloned().collect();
                    if got.len() < n {
                        return Err(usage(format!("{name} needs a value: {name} {expected}")));
                    }
                    rest.by_ref().take(n).for_each(drop);
                    got
                }
            };
            values.push((f.name, got));
        }
        Ok(Given { command: spec.name, values, positional })
    }

    fn get(&self, name: &str) -> Option<&[String]> {
        self.values.iter().find(|(n, _)| *n == name).map(|(_, v)| v.as_slice())
    }

    fn switch(&self, name: &str) -> bool {
        self.get(name).is_some()
    }

    fn path(&self, name: &str) -> Option<PathBuf> {
        self.get(name).map(|v| PathBuf::from(&v[0]))
    }

    fn required_path(&self, name: &str, metavar: &str) -> Result<PathBuf, ToolError> {
        self.path(name).ok_or_else(|| {
            ToolError::Usage(format!("s2smvs {}: missing {name} {metavar} (see --help)", self.command))
        })
    }

    /// Value `i` of `name` parsed as `T`; `what` describes the expected value.
    fn number<T: FromStr>(&self, name: &str, i: usize, what: &str) -> Result<Option<T>, ToolError> {
        let Some(values) = self.get(name) else { return Ok(None) };
        let text = &values[i];
        text.parse().map(Some).map_err(|_| ToolError::Usage(format!("{name} {text}: expected {what}")))
    }

    fn parsed<T: FromStr<Err = ToolError>>(&self, name: &str) -> Result<Option<T>, ToolError> {
        self.get(name).map(|v| v[0].parse()).transpose()
    }
}

/// Parses the arguments after the program name.
pub fn parse(args: &[String]) -> Result<Command, ToolError> {
    let Some((first, rest)) = args.split_first() else {
        return Err(ToolError::Usage(
            "no command given; expected demo, reconstruct, plan, fuse or eval (see s2smvs --help)".into(),
        ));
    };
    match first.as_str() {
        "--help" | "-h" | "help" => {
            let topic = rest.first().and_then(|t| COMMANDS.iter().find(|s| s.name == t));
            return Ok(Command::Help(topic.map_or_else(main_help, |s| command_help(s))));
        }
        "--version" | "-V" => return Ok(Command::Version),
        _ => {}
    }
    let spec = COMMANDS.iter().find(|s| s.name == first).ok_or_else(|| {
        ToolError::Usage(format!(
            "unknown command {first:?}; expected demo, reconstruct, plan, fuse or eval (see s2smvs --help)"
        ))
    })?;
    if rest.iter().any(|t| is_help(t)) {
        return Ok(Command::Help(command_help(spec)));
    }
    let given = Given::parse(spec, rest)?;
    match spec.name {
        "demo" => demo(&given).map(Command::Demo),
        "reconstruct" if given.get("--plan").is_some() || given.get("--chunk").is_some() => {
            chunk(&given).map(Command::Chunk)
        }
        "reconstruct" => reconstruct(&given).map(Command::Reconstruct),
        "plan" => reconstruct(&given).map(Command::Plan),
        "fuse" => fuse(&given).map(Command::Fuse),
        _ => eval(&given).map(Command::Eval),
    }
}

fn demo(given: &Given) -> Result<DemoArgs, ToolError> {
    let defaults = DemoArgs::default();
    let args = DemoArgs {
        out: given.path("--out").unwrap_or_else(|| DEFAULT_OUT.into()),
        size: given.parsed("--size")?,
        views: given.number("--views", 0, "a whole number of views")?.unwrap_or(defaults.views),
        progress: true,
    };
    args.validate()?;
    Ok(args)
}

fn chunk(given: &Given) -> Result<ChunkArgs, ToolError> {
    let usage = |m: String| ToolError::Usage(format!("s2smvs reconstruct: {m}"));
    if let Some((other, _)) = given.values.iter().find(|(n, _)| !["--plan", "--chunk"].contains(n)) {
        return Err(usage(format!(
            "{other} cannot go with --plan: the plan holds the run's inputs and options"
        )));
    }
    let plan = given.required_path("--plan", "DIR/plan.json")?;
    let chunk = given
        .number("--chunk", 0, "a chunk index (0, 1, ...)")?
        .ok_or_else(|| usage("--plan needs --chunk K".into()))?;
    Ok(ChunkArgs { plan, chunk })
}

fn fuse(given: &Given) -> Result<FuseArgs, ToolError> {
    let dir = given
        .positional
        .clone()
        .ok_or_else(|| ToolError::Usage("s2smvs fuse: missing DIR, the folder of plan.json".into()))?;
    Ok(FuseArgs { dir: dir.into() })
}

fn reconstruct(given: &Given) -> Result<ReconstructArgs, ToolError> {
    let usage = |m: &str| ToolError::Usage(format!("s2smvs {}: {m}", given.command));
    let input = match (given.path("--colmap"), given.path("--images"), given.path("--cameras")) {
        (Some(sparse), Some(images), None) => Input::Colmap { sparse, images },
        (None, None, Some(json)) => Input::Cameras(json),
        (Some(_), None, None) => return Err(usage("--colmap needs --images IMAGE_DIR")),
        (None, Some(_), None) => return Err(usage("--images needs --colmap SPARSE_DIR")),
        (_, Some(_), Some(_)) => {
            return Err(usage(
                "--images goes with --colmap; image paths in a camera JSON file are relative to it",
            ))
        }
        (Some(_), _, Some(_)) => return Err(usage("--colmap and --cameras are alternatives; give one")),
        (None, None, None) => {
            return Err(usage(
                "missing input: --colmap SPARSE_DIR --images IMAGE_DIR, or --cameras FILE.json",
            ))
        }
    };
    let depth_range = match (
        given.number::<f64>("--depth-range", 0, "a number")?,
        given.number::<f64>("--depth-range", 1, "a number")?,
    ) {
        (Some(min), Some(max)) => {
            let bad = |reason: String| ToolError::Usage(format!("--depth-range {min} {max}: {reason}"));
            // Rust parses "inf" and "NaN" as numbers; say so rather than compare them.
            if !(min.is_finite() && max.is_finite()) {
                return Err(bad("both values must be finite numbers".into()));
            }
            Some(DepthRange::new(min, max).map_err(|e| bad(e.to_string()))?)
        }
        _ => None,
    };
    let args = ReconstructArgs {
        input,
        out: given.required_path("--out", "DIR")?,
        views_per_chunk: given
            .number("--views-per-chunk", 0, "a whole number of views")?
            .unwrap_or(DEFAULT_VIEWS_PER_CHUNK),
        size: given.parsed("--size")?,
        depth_range,
        weights: given.path("--weights"),
        overwrite: given.switch("--overwrite"),
        colmap: !given.switch("--no-colmap"),
        progress: true,
    };
    args.validate()?;
    Ok(args)
}

fn eval(given: &Given) -> Result<EvalArgs, ToolError> {
    Ok(EvalArgs {
        pred: given.required_path("--pred", "DIR")?,
        gt: given.required_path("--gt", "SCENE_DIR")?,
        json: given.path("--json"),
    })
}

#[cfg(test)]
mod tests {
    use super::super::processing_size::ProcessingSize;
    use super::*;

    fn parse_line(line: &str) -> Result<Command, ToolError> {
        parse(&line.split_whitespace().map(String::from).collect::<Vec<_>>())
    }

    fn usage_error(line: &str) -> String {
        match parse_line(line) {
            Err(e @ ToolError::Usage(_)) => e.to_string(),
            other => panic!("{line:?}: expected a usage error, got {other:?}"),
        }
    }

    #[test]
    fn reconstruct_with_every_flag() {
        let line =
            "reconstruct --colmap m/sparse --images m/images --out o --views-per-chunk 5 --size 336x252 \
                    --depth-range 0.5 20 --weights w.safetensors --overwrite --no-colmap";
        let Command::Reconstruct(a) = parse_line(line).unwrap() else { panic!() };
        assert_eq!(a.input, Input::Colmap { sparse: "m/sparse".into(), images: "m/images".into() });
        assert_eq!(a.out, PathBuf::from("o"));
        assert_eq!(a.views_per_chunk, 5);
        assert_eq!(a.size, Some(ProcessingSize { height: 336, width: 252 }));
        assert_eq!(a.depth_range, Some(DepthRange { min: 0.5, max: 20.0 }));
        assert_eq!(a.weights, Some(PathBuf::from("w.safetensors")));
        assert!(a.overwrite && !a.colmap);
    }

    #[test]
    fn reconstruct_defaults_and_json_input() {
        let Command::Reconstruct(a) = parse_line("reconstruct --cameras c.json --out=o").unwrap() else {
            panic!()
        };
        let expected = ReconstructArgs {
            progress: true,
            ..ReconstructArgs::new(Input::Cameras("c.json".into()), "o".into())
        };
        assert_eq!(a, expected);
        assert!(a.colmap && !a.overwrite && a.size.is_none() && a.depth_range.is_none());
        assert_eq!(a.views_per_chunk, 8);
    }

    #[test]
    fn errors_name_the_flag() {
        for (line, says) in [
            ("reconstruct --colmap s --images i --out o --bogus", "unknown flag --bogus"),
            ("reconstruct --colmap s --images i --out", "--out needs a value"),
            ("reconstruct --colmap s --images i --out --overwrite", "--out needs a value"),
            (
                "reconstruct --colmap s --images i --out o --depth-range 1",
                "--depth-range needs a value: --depth-range MIN MAX",
            ),
            (
                "reconstruct --colmap s --images i --out o --depth-range 1 x",
                "--depth-range x: expected a number",
            ),
            ("reconstruct --colmap s --images i --out o --depth-range 5 1", "--depth-range 5 1"),
            ("reconstruct --colmap s --images i --out o --views-per-chunk 1", "--views-per-chunk 1"),
            ("reconstruct --colmap s --images i --out o --views-per-chunk many", "--views-per-chunk many"),
            ("reconstruct --colmap s --images i --out o --size 100x100", "--size 100x100"),
            ("reconstruct --colmap s --images i --out o --out p", "--out is given more than once"),
            ("reconstruct --colmap s --images i --out o stray", "unexpected argument \"stray\""),
            ("reconstruct --colmap s --images i --out o --overwrite=yes", "--overwrite takes no value"),
            ("reconstruct --colmap s --images i", "missing --out DIR"),
            ("reconstruct --colmap s --out o", "--colmap needs --images"),
            ("reconstruct --images i --out o", "--images needs --colmap"),
            ("reconstruct --cameras c.json --images i --out o", "--images goes with --colmap"),
            ("reconstruct --cameras c.json --colmap s --out o", "alternatives"),
            ("reconstruct --out o", "missing input"),
            ("eval --pred p", "missing --gt SCENE_DIR"),
            ("eval --gt g", "missing --pred DIR"),
            ("demo --views 1", "--views 1"),
            ("demo --views", "--views needs a value"),
            ("frobnicate", "unknown command \"frobnicate\""),
            ("", "no command given"),
        ] {
            let e = usage_error(line);
            assert!(e.contains(says), "{line:?}: {e:?} should contain {says:?}");
        }
    }

    #[test]
    fn help_is_on_every_command_and_lists_every_flag() {
        for spec in COMMANDS {
            for line in [
                format!("{} --help", spec.name),
                format!("{} --out x -h", spec.name),
                format!("help {}", spec.name),
            ] {
                let Command::Help(text) = parse_line(&line).unwrap() else { panic!("{line}") };
                assert!(text.contains(spec.usage), "{line}");
                for f in spec.flags {
                    assert!(text.contains(f.name), "{line}: {} missing", f.name);
                }
            }
        }
        let Command::Help(text) = parse_line("--help").unwrap() else { panic!() };
        assert!(COMMANDS.iter().all(|s| text.contains(s.name)));
        assert_eq!(parse_line("--version").unwrap(), Command::Version);
    }

    #[test]
    fn help_lines_are_wrapped() {
        assert_eq!(wrap("a bb ccc dddd", 6), ["a bb", "ccc", "dddd"]);
        let Command::Help(text) = parse_line("reconstruct --help").unwrap() else { panic!() };
        assert!(
            text.lines().filter(|l| l.starts_with("  ")).all(|l| l.chars().count() <= HELP_WIDTH),
            "{text}"
        );
    }

    #[test]
    fn eval_and_demo() {
        let Command::Eval(e) = parse_line("eval --pred p --gt g --json s.json").unwrap() else { panic!() };
        assert_eq!(e, EvalArgs { pred: "p".into(), gt: "g".into(), json: Some("s.json".into()) });
        let Command::Demo(d) = parse_line("demo").unwrap() else { panic!() };
        assert_eq!((d.out, d.views, d.size), (PathBuf::from("s2smvs-demo"), 8, None));
        let Command::Demo(d) = parse_line("demo --out x --size 112x168 --views 12").unwrap() else {
            panic!()
        };
        assert_eq!(
            (d.out, d.views, d.size),
            (PathBuf::from("x"), 12, Some(ProcessingSize { height: 112, width: 168 }))
        );
    }

    #[test]
    fn plan_chunk_and_fuse() {
        let Command::Plan(p) = parse_line("plan --colmap s --images i --out o --views-per-chunk 4").unwrap()
        else {
            panic!()
        };
        assert_eq!((p.out, p.views_per_chunk), (PathBuf::from("o"), 4));
        let Command::Chunk(c) = parse_line("reconstruct --plan o/plan.json --chunk 3").unwrap() else {
            panic!()
        };
        assert_eq!(c, ChunkArgs { plan: "o/plan.json".into(), chunk: 3 });
        let Command::Fuse(f) = parse_line("fuse o").unwrap() else { panic!() };
        assert_eq!(f, FuseArgs { dir: "o".into() });
        for (line, says) in [
            ("reconstruct --plan o/plan.json", "--plan needs --chunk K"),
            ("reconstruct --chunk 1", "missing --plan"),
            ("reconstruct --plan o/plan.json --chunk x", "--chunk x"),
            ("reconstruct --plan o/plan.json --chunk -1", "--chunk -1"),
            ("reconstruct --plan o/plan.json --chunk 1 --size 28x28", "--size cannot go with --plan"),
            ("plan --colmap s --images i", "s2smvs plan: missing --out DIR"),
            ("plan --colmap s --images i --out o --plan p", "unknown flag --plan"),
            ("fuse", "missing DIR"),
            ("fuse a b", "unexpected argument \"b\""),
            ("fuse a --out b", "unknown flag --out"),
        ] {
            let e = usage_error(line);
            assert!(e.contains(says), "{line:?}: {e:?} should contain {says:?}");
        }
    }
}
