//! `vlink serve` and `vlink user`: the flags handed to the server, and its users.

use super::args::{ServeArgs, UserAction};
use super::failure::Failure;
use super::output;
use super::parse::number;
use crate::server;

/// `vlink serve`: the flags checked and resolved with the environment and the config file,
/// then the server until it stops.
pub(crate) fn serve(cmd: ServeArgs) -> Result<(), Failure> {
    let ServeArgs {
        addr,
        data_dir,
        urdf,
        arm,
        ros_master_uri,
        camera,
        time_scale,
        sim_layout,
        web_dir,
        camera_info,
        tag_id,
        tag_size_m,
        session_idle_secs,
        session_max_secs,
        header_timeout_secs,
        idle_timeout_secs,
        max_connections_per_client,
        foxglove_addr,
        recordings_max_mb,
        config,
    } = cmd;
    let opt = |name: &str, v: Option<String>| -> Result<Option<f64>, String> {
        v.map(|t| number(name, &t)).transpose()
    };
    let tag_id = match tag_id {
        Some(t) => Some(
            t.parse::<u32>()
                .map_err(|_| format!("--tag-id '{t}' is not a tag number"))?,
        ),
        None => None,
    };
    let tag_size_m = match tag_size_m {
        Some(t) => Some(number("--tag-size-m", &t)?),
        None => None,
    };
    let time_scale = match time_scale {
        Some(t) => Some(number("--time-scale", &t)?),
        None => None,
    };
    let flags = server::ServeFlags {
        addr,
        data_dir,
        urdf,
        arm,
        ros_master_uri,
        camera,
        time_scale,
        sim_layout,
        web_dir,
        camera_info,
        tag_id,
        tag_size_m,
        session_idle_secs: opt("--session-idle-secs", session_idle_secs)?,
        session_max_secs: opt("--session-max-secs", session_max_secs)?,
        header_timeout_secs: opt("--header-timeout-secs", header_timeout_secs)?,
        idle_timeout_secs: opt("--idle-timeout-secs", idle_timeout_secs)?,
        max_connections_per_client: opt(
            "--max-connections-per-client",
            max_connections_per_client,
        )?,
        foxglove_addr,
        recordings_max_mb: opt("--recordings-max-mb", recordings_max_mb)?,
        config,
    };
    let cfg = server::ServeConfig::resolve(&flags)?;
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "vlink=info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(|e| format!("cannot start the runtime: {e}"))?;
    Ok(rt.block_on(server::run(cfg))?)
}

/// `vlink user add`: the password is standard input's first line.
pub(crate) fn user(action: UserAction) -> Result<(), Failure> {
    let UserAction::Add {
        name,
        role,
        data_dir,
    } = action;
    let mut password = String::new();
    std::io::stdin()
        .read_line(&mut password)
        .map_err(|e| format!("cannot read the password from standard input: {e}"))?;
    let password = password.trim_end_matches(['\n', '\r']);
    server::add_user(&data_dir, &name, &role, password)?;
    output::text(|w| writeln!(w, "user {name} ({role}) saved in {}", data_dir.display()))
}
