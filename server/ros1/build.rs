//! Generates the ROS 1 message types from the definitions vendored in `assets/ros/` (one folder
//! per package, each with its package.xml). No ROS installation and no ROS_PACKAGE_PATH: the
//! search path is only that folder, so a build here and a build on a robot's computer produce
//! the same types (and md5 sums).

use std::path::PathBuf;

fn main() {
    let manifest =
        PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").expect("cargo sets CARGO_MANIFEST_DIR"));
    let assets = manifest.join("../../assets/ros");
    println!("cargo:rerun-if-changed={}", assets.display());
    let (source, dependent_paths) =
        roslibrust_codegen::find_and_generate_ros_messages_without_ros_package_path(vec![
            assets.clone()
        ])
        .unwrap_or_else(|e| panic!("generating ROS 1 messages from {}: {e}", assets.display()));
    for path in dependent_paths {
        println!("cargo:rerun-if-changed={}", path.display());
    }
    let out = PathBuf::from(std::env::var("OUT_DIR").expect("cargo sets OUT_DIR"))
        .join("ros1_messages.rs");
    std::fs::write(&out, source.to_string())
        .unwrap_or_else(|e| panic!("writing {}: {e}", out.display()));
}
