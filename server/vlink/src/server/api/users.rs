//! `vlink user add` (the CLI): a user with a hashed password.

use crate::server::auth::{hash_password, Role};

/// `vlink user add`: hashes a password read from standard input.
pub fn add_user(
    data_dir: &std::path::Path,
    name: &str,
    role: &str,
    password: &str,
) -> Result<(), String> {
    if Role::parse(role).is_none() {
        return Err(format!(
            "--role: '{role}' is not viewer, technician or trainer"
        ));
    }
    if name.is_empty()
        || name.len() > 64
        || !name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-' || c == '.')
    {
        return Err(format!(
            "user name '{name}': 1-64 letters, digits, '_', '-' or '.'"
        ));
    }
    if password.chars().count() < 8 {
        return Err("the password must have at least 8 characters".into());
    }
    let db = crate::server::db::Db::open(data_dir)?;
    db.add_user(name, role, &hash_password(password)?)
        .map_err(|e| e.to_string())?;
    db.audit(
        "cli",
        "system",
        "user_added",
        &format!("{name} as {role}"),
        None,
    )
    .map_err(|e| e.to_string())
}
