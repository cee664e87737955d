//! Generates the Rust message types from the vendored `.msg` / `.srv` files
//! in `msgs/` (roslibrust's code generator; no ROS install needed).

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let root = std::path::PathBuf::from(std::env::var("CARGO_MANIFEST_DIR")?).join("msgs");
    let (source, paths) =
        roslibrust::codegen::find_and_generate_ros_messages_without_ros_package_path(vec![root])?;
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?).join("messages.rs");
    std::fs::write(out, source.to_string())?;
    for p in &paths {
        println!("cargo:rerun-if-changed={}", p.display());
    }
    println!("cargo:rerun-if-changed=msgs");
    Ok(())
}
