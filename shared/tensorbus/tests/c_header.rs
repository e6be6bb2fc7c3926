//! The C declaration of the live wire types (`include/dualpath_live.h`) matches the Rust
//! `#[repr(C)]` types of `live.rs`: every struct size and alignment, every field offset, every
//! constant, the iceoryx2 type names and the service names. C clients map this layout
//! straight onto iceoryx2's shared memory, so a field moved or resized on one side only
//! would be read as garbage, not rejected; this test compiles a small C program against the
//! header, runs it and compares each line it prints with the Rust value.
//!
//! It needs a C compiler (`$CC`, else `cc`); where none can be started it says so and
//! passes.

use std::collections::BTreeMap;
use std::mem::{align_of, offset_of, size_of};
use std::path::{Path, PathBuf};
use std::process::Command;

use dualpath_tensorbus::iceoryx2::prelude::ZeroCopySend;
use dualpath_tensorbus::{
    BoundedText, CameraFrameHeader, DecisionMessage, DriveCommand, InstanceId, LiveService, PixelFormat,
    CAMERA_MAGIC, CAMERA_VERSION, DECISION_MAGIC, DECISION_RECORD_CAP, DECISION_VERSION, MAX_CAMERA_SIDE,
};

/// The instance the C program formats the service names with.
const INSTANCE: &str = "c-header-test";

fn include_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../include")
}

fn header_path() -> PathBuf {
    include_dir().join("dualpath_live.h")
}

/// The C program: one `key value` line per size, alignment, offset and constant.
fn c_program() -> String {
    let mut c = String::from(
        r#"#include <stddef.h>
#include <stdio.h>
#include "dualpath_live.h"

#define SIZE(T) printf(#T " %llu\n", (unsigned long long)sizeof(T))
#define ALIGN(T) do { struct align_##T { char c; T t; }; \
    printf(#T ".align %llu\n", (unsigned long long)offsetof(struct align_##T, t)); } while (0)
#define OFFSET(T, f) printf(#T "." #f " %llu\n", (unsigned long long)offsetof(T, f))
#define CONST(C) printf(#C " %llu\n", (unsigned long long)(C))
#define STR(S) printf(#S " %s\n", S)

int main(void) {
    char name[128];
"#,
    );
    c.push_str("    SIZE(dualpath_camera_frame_header);\n");
    c.push_str("    ALIGN(dualpath_camera_frame_header);\n");
    for field in CAMERA_FIELDS {
        c.push_str(&format!("    OFFSET(dualpath_camera_frame_header, {field});\n"));
    }
    c.push_str("    SIZE(dualpath_decision_message);\n");
    c.push_str("    ALIGN(dualpath_decision_message);\n");
    for field in DECISION_FIELDS {
        c.push_str(&format!("    OFFSET(dualpath_decision_message, {field});\n"));
    }
    c.push_str("    printf(\"dualpath_decision_message.record.len %llu\\n\", (unsigned long long)sizeof(((dualpath_decision_message *)0)->record));\n");
    for name in CONSTANTS {
        c.push_str(&format!("    CONST({name});\n"));
    }
    for name in STRINGS {
        c.push_str(&format!("    STR({name});\n"));
    }
    for name in ["DUALPATH_FRAMES_SERVICE_FMT", "DUALPATH_DECISIONS_SERVICE_FMT"] {
        c.push_str(&format!(
            "    snprintf(name, sizeof name, {name}, \"{INSTANCE}\");\n    printf(\"{name} %s\\n\", name);\n"
        ));
    }
    c.push_str(&format!(
        "    printf(\"DUALPATH_FRAMES_SERVICE_SUFFIX %s\\n\", DUALPATH_SERVICE_PREFIX \"{INSTANCE}\" DUALPATH_FRAMES_SERVICE_SUFFIX);\n"
    ));
    c.push_str(&format!(
        "    printf(\"DUALPATH_DECISIONS_SERVICE_SUFFIX %s\\n\", DUALPATH_SERVICE_PREFIX \"{INSTANCE}\" DUALPATH_DECISIONS_SERVICE_SUFFIX);\n"
    ));
    c.push_str("    return 0;\n}\n");
    c
}

const CAMERA_FIELDS: [&str; 14] = [
    "magic",
    "version",
    "source_id",
    "frame_id",
    "capture_ns",
    "speed_mps",
    "accel_mps2",
    "yaw_rate_rps",
    "command",
    "pixel_format",
    "width",
    "height",
    "stride",
    "sequence",
];

const DECISION_FIELDS: [&str; 8] =
    ["magic", "version", "source_id", "frame_id", "capture_ns", "decided_ns", "record_len", "record"];

const CONSTANTS: [&str; 13] = [
    "DUALPATH_CAMERA_MAGIC",
    "DUALPATH_CAMERA_VERSION",
    "DUALPATH_DECISION_MAGIC",
    "DUALPATH_DECISION_VERSION",
    "DUALPATH_MAX_CAMERA_SIDE",
    "DUALPATH_DECISION_RECORD_CAP",
    "DUALPATH_PIXEL_FORMAT_RGB8",
    "DUALPATH_PIXEL_FORMAT_BGR8",
    "DUALPATH_PIXEL_FORMAT_RGBA8",
    "DUALPATH_COMMAND_STRAIGHT",
    "DUALPATH_COMMAND_LEFT",
    "DUALPATH_COMMAND_RIGHT",
    "DUALPATH_COMMAND_UNKNOWN",
];

const STRINGS: [&str; 2] = ["DUALPATH_CAMERA_FRAME_TYPE_NAME", "DUALPATH_DECISION_TYPE_NAME"];

/// What each line of the C program must say, from the Rust side.
fn expected() -> BTreeMap<String, String> {
    let mut e = BTreeMap::new();
    let mut put = |k: &str, v: String| {
        e.insert(k.to_string(), v);
    };

    macro_rules! offsets {
        ($c:literal, $t:ty, [$($f:ident),*]) => {
            $( put(concat!($c, ".", stringify!($f)), offset_of!($t, $f).to_string()); )*
        };
    }

    put("dualpath_camera_frame_header", size_of::<CameraFrameHeader>().to_string());
    put("dualpath_camera_frame_header.align", align_of::<CameraFrameHeader>().to_string());
    offsets!(
        "dualpath_camera_frame_header",
        CameraFrameHeader,
        [
            magic,
            version,
            source_id,
            frame_id,
            capture_ns,
            speed_mps,
            accel_mps2,
            yaw_rate_rps,
            command,
            pixel_format,
            width,
            height,
            stride,
            sequence
        ]
    );

    put("dualpath_decision_message", size_of::<DecisionMessage>().to_string());
    put("dualpath_decision_message.align", align_of::<DecisionMessage>().to_string());
    offsets!(
        "dualpath_decision_message",
        DecisionMessage,
        [magic, version, source_id, frame_id, capture_ns, decided_ns]
    );
    // `BoundedText<N>` is `#[repr(C)] { len: u32, bytes: [u8; N] }` with private fields: its
    // `len` sits at its start and its bytes right after (no padding between a `u32` and a
    // byte array), which its size and alignment confirm.
    type Record = BoundedText<DECISION_RECORD_CAP>;
    assert_eq!(size_of::<Record>(), 4 + DECISION_RECORD_CAP, "BoundedText<{DECISION_RECORD_CAP}> size");
    assert_eq!(align_of::<Record>(), 4, "BoundedText<{DECISION_RECORD_CAP}> alignment");
    let record = offset_of!(DecisionMessage, record);
    put("dualpath_decision_message.record_len", record.to_string());
    put("dualpath_decision_message.record", (record + 4).to_string());
    put("dualpath_decision_message.record.len", DECISION_RECORD_CAP.to_string());

    put("DUALPATH_CAMERA_MAGIC", CAMERA_MAGIC.to_string());
    put("DUALPATH_CAMERA_VERSION", CAMERA_VERSION.to_string());
    put("DUALPATH_DECISION_MAGIC", DECISION_MAGIC.to_string());
    put("DUALPATH_DECISION_VERSION", DECISION_VERSION.to_string());
    put("DUALPATH_MAX_CAMERA_SIDE", MAX_CAMERA_SIDE.to_string());
    put("DUALPATH_DECISION_RECORD_CAP", DECISION_RECORD_CAP.to_string());
    put("DUALPATH_PIXEL_FORMAT_RGB8", PixelFormat::Rgb8.code().to_string());
    put("DUALPATH_PIXEL_FORMAT_BGR8", PixelFormat::Bgr8.code().to_string());
    put("DUALPATH_PIXEL_FORMAT_RGBA8", PixelFormat::Rgba8.code().to_string());
    put("DUALPATH_COMMAND_STRAIGHT", DriveCommand::Straight.code().to_string());
    put("DUALPATH_COMMAND_LEFT", DriveCommand::Left.code().to_string());
    put("DUALPATH_COMMAND_RIGHT", DriveCommand::Right.code().to_string());
    put("DUALPATH_COMMAND_UNKNOWN", DriveCommand::Unknown.code().to_string());

    // SAFETY: `type_name` only returns the name given by `#[type_name(...)]`; its safety
    // contract concerns using that name to map memory, which this test checks, not does.
    let (frame_type, decision_type) = unsafe {
        (<CameraFrameHeader as ZeroCopySend>::type_name(), <DecisionMessage as ZeroCopySend>::type_name())
    };
    put("DUALPATH_CAMERA_FRAME_TYPE_NAME", frame_type.to_string());
    put("DUALPATH_DECISION_TYPE_NAME", decision_type.to_string());

    let instance = InstanceId::new(INSTANCE).unwrap();
    let frames = LiveService::Frames.service_name(&instance);
    let decisions = LiveService::Decisions.service_name(&instance);
    put("DUALPATH_FRAMES_SERVICE_FMT", frames.clone());
    put("DUALPATH_DECISIONS_SERVICE_FMT", decisions.clone());
    put("DUALPATH_FRAMES_SERVICE_SUFFIX", frames);
    put("DUALPATH_DECISIONS_SERVICE_SUFFIX", decisions);
    e
}

/// The C compiler command: `$CC` (split on whitespace, so `ccache cc` works), else `cc`.
fn compiler() -> (String, Vec<String>) {
    let cc = std::env::var("CC").ok().filter(|s| !s.trim().is_empty()).unwrap_or_else(|| "cc".into());
    let mut words = cc.split_whitespace().map(str::to_string);
    let program = words.next().unwrap_or_else(|| "cc".into());
    (program, words.collect())
}

/// A scratch folder, removed on drop.
struct TempDir(PathBuf);

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Runs `cc args...`; `None` when the compiler cannot be started at all.
fn run_cc(cc: &(String, Vec<String>), args: &[&str]) -> Option<std::process::Output> {
    match Command::new(&cc.0).args(&cc.1).args(args).output() {
        Ok(out) => Some(out),
        Err(e) => {
            println!("c_header: skipped: cannot start the C compiler `{}`: {e}", cc.0);
            None
        }
    }
}

#[test]
fn c_layout_matches_rust() {
    let cc = compiler();
    let dir = TempDir(std::env::temp_dir().join(format!("dualpath-c-header-{}", std::process::id())));
    std::fs::create_dir_all(&dir.0).unwrap();
    let source = dir.0.join("layout.c");
    let binary = dir.0.join("layout");
    std::fs::write(&source, c_program()).unwrap();
    let include = format!("-I{}", include_dir().display());
    let (source_s, binary_s) = (source.to_str().unwrap(), binary.to_str().unwrap());

    // The header alone is strict C99 (the `_Static_assert`s are then skipped)...
    let Some(out) = run_cc(
        &cc,
        &["-std=c99", "-pedantic", "-Wall", "-Wextra", "-Werror", "-fsyntax-only", &include, source_s],
    ) else {
        return;
    };
    assert!(out.status.success(), "the header is not clean C99:\n{}", String::from_utf8_lossy(&out.stderr));
    // ...and the program is built as C11, where the header's `_Static_assert`s hold.
    let Some(out) =
        run_cc(&cc, &["-std=c11", "-Wall", "-Wextra", "-Werror", &include, source_s, "-o", binary_s])
    else {
        return;
    };
    assert!(
        out.status.success(),
        "the C program does not compile:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );

    let out = Command::new(&binary).output().expect("run the C program");
    assert!(out.status.success(), "the C program failed: {:?}", out.status);
    let stdout = String::from_utf8(out.stdout).unwrap();

    let expected = expected();
    let mut seen = BTreeMap::new();
    for line in stdout.lines() {
        let (name, c_value) = line.split_once(' ').unwrap_or_else(|| panic!("C printed `{line}`"));
        let rust =
            expected.get(name).unwrap_or_else(|| panic!("C printed `{name}`, which Rust has no value for"));
        assert_eq!(c_value, rust, "{name}: C says {c_value}, Rust says {rust}");
        seen.insert(name.to_string(), ());
    }
    for name in expected.keys() {
        assert!(seen.contains_key(name), "{name}: Rust has a value, the C program printed none");
    }
    println!("c_header: {} values agree between C and Rust", seen.len());
}

#[test]
fn header_names_the_rust_type_names() {
    let text = std::fs::read_to_string(header_path()).unwrap();
    for name in ["\"dualpath.CameraFrame.v1\"", "\"dualpath.Decision.v1\""] {
        assert!(text.contains(name), "include/dualpath_live.h does not contain {name}");
    }
    // SAFETY: as in `expected`: only the name is read.
    let rust = unsafe {
        [<CameraFrameHeader as ZeroCopySend>::type_name(), <DecisionMessage as ZeroCopySend>::type_name()]
    };
    assert_eq!(rust, ["dualpath.CameraFrame.v1", "dualpath.Decision.v1"]);
}
