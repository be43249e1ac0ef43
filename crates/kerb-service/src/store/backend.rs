//! The two databases kerb keeps its state in, and the few places their SQL differs. Every
//! other statement is written once, in SQL both accept (`$1`-style parameters, which sqlx
//! binds by number on SQLite too).

use super::StoreError;
use sqlx::migrate::Migrator;

/// SQLite's migrations.
static SQLITE_MIGRATIONS: Migrator = sqlx::migrate!("../../migrations/sqlite");
/// PostgreSQL's migrations.
static POSTGRES_MIGRATIONS: Migrator = sqlx::migrate!("../../migrations/postgres");

/// Which database a URL names.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backend {
    /// One file, the embedded default (`sqlite://path`).
    Sqlite,
    /// A server shared by a fleet of workers (`postgres://…` or `postgresql://…`).
    Postgres,
}

impl Backend {
    /// The backend of a database URL, by its scheme.
    pub fn of_url(url: &str) -> Result<Backend, StoreError> {
        let scheme = url.split_once(':').map_or("", |(scheme, _)| scheme);
        match scheme {
            "sqlite" => Ok(Backend::Sqlite),
            "postgres" | "postgresql" => Ok(Backend::Postgres),
            _ => Err(StoreError::UnsupportedUrl(format!(
                "`{}` is not a database URL kerb knows: use sqlite://<path> or \
                 postgres://<user>@<host>/<database>",
                redacted(url)
            ))),
        }
    }

    /// The migrations of this backend's schema.
    pub fn migrator(self) -> &'static Migrator {
        match self {
            Backend::Sqlite => &SQLITE_MIGRATIONS,
            Backend::Postgres => &POSTGRES_MIGRATIONS,
        }
    }

    /// The value a new job's `seq` takes: PostgreSQL draws it from the column's sequence, so
    /// concurrent submissions never collide; SQLite serialises writers, so the next number is
    /// safe to compute in the statement.
    pub fn next_seq(self) -> &'static str {
        match self {
            Backend::Sqlite => "(SELECT COALESCE(MAX(seq), 0) + 1 FROM jobs)",
            Backend::Postgres => "DEFAULT",
        }
    }

    /// What the claim's row lookup adds so that concurrent claims pass over each other's
    /// rows instead of queueing on them. SQLite has one writer at a time, so needs none.
    pub fn skip_locked(self) -> &'static str {
        match self {
            Backend::Sqlite => "",
            Backend::Postgres => "FOR UPDATE SKIP LOCKED",
        }
    }

    /// How a write transaction starts: SQLite takes the write lock at once (a deferred
    /// transaction that later writes can fail with `SQLITE_BUSY` instead of waiting);
    /// PostgreSQL locks rows as statements touch them.
    pub fn begin_write(self) -> &'static str {
        match self {
            Backend::Sqlite => "BEGIN IMMEDIATE",
            Backend::Postgres => "BEGIN",
        }
    }
}

/// A URL with its password replaced, fit for an error message or a log line.
pub fn redacted(url: &str) -> String {
    match url::Url::parse(url) {
        Ok(mut parsed) if parsed.password().is_some() => {
            let _ = parsed.set_password(Some("***"));
            parsed.to_string()
        }
        _ => url.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backends_by_scheme() {
        assert_eq!(Backend::of_url("sqlite://x.db").unwrap(), Backend::Sqlite);
        assert_eq!(
            Backend::of_url("postgres://u@h/db").unwrap(),
            Backend::Postgres
        );
        assert_eq!(
            Backend::of_url("postgresql://u@h/db").unwrap(),
            Backend::Postgres
        );
        let refused = Backend::of_url("mysql://u:secret@h/db").unwrap_err();
        let message = refused.to_string();
        assert!(
            message.contains("sqlite://") && !message.contains("secret"),
            "{message}"
        );
    }
}
