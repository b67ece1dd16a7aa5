//! Standard output and standard error, for every command. A result is printed as pretty JSON
//! (one document) or as the command's text, through one lock on standard output.
//!
//! A reader that closes the pipe early (`vlink fk ... | head -1`) ends the command quietly: the
//! write's broken pipe becomes [`Failure::Closed`], which exits 0 without a word, where
//! `println!` would have panicked ("failed printing to stdout: Broken pipe").

use super::failure::Failure;
use serde::Serialize;
use std::io::{self, Write};

/// Where a command writes its text.
pub(crate) type Out<'a> = dyn Write + 'a;

/// A command's result: `value` as JSON with `--json`, else the text `text` writes.
pub(crate) fn emit<T, F>(json: bool, value: &T, text: F) -> Result<(), Failure>
where
    T: Serialize,
    F: FnOnce(&mut Out) -> io::Result<()>,
{
    if json {
        self::json(value)
    } else {
        self::text(text)
    }
}

/// `value` as pretty JSON and a newline.
pub(crate) fn json<T: Serialize>(value: &T) -> Result<(), Failure> {
    let s = serde_json::to_string_pretty(value)
        .map_err(|e| format!("cannot encode the result: {e}"))?;
    text(|w| writeln!(w, "{s}"))
}

/// Whatever `write` writes, flushed before returning.
pub(crate) fn text<F>(write: F) -> Result<(), Failure>
where
    F: FnOnce(&mut Out) -> io::Result<()>,
{
    write_to(&mut io::stdout().lock(), write)
}

fn write_to<F>(out: &mut Out, write: F) -> Result<(), Failure>
where
    F: FnOnce(&mut Out) -> io::Result<()>,
{
    write(&mut *out)
        .and_then(|()| out.flush())
        .map_err(|e| match e.kind() {
            io::ErrorKind::BrokenPipe => Failure::Closed,
            _ => Failure::Message(format!("cannot write to standard output: {e}")),
        })
}

/// `vlink: MESSAGE` on standard error, one line. A closed standard error is let be.
pub(crate) fn error(message: &str) {
    let _ = writeln!(io::stderr().lock(), "vlink: {message}");
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Takes `room` bytes, then fails every write with `kind`.
    struct Pipe {
        room: usize,
        kind: io::ErrorKind,
        got: Vec<u8>,
    }

    impl Write for Pipe {
        fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
            if self.room == 0 {
                return Err(self.kind.into());
            }
            let n = buf.len().min(self.room);
            self.room -= n;
            self.got.extend_from_slice(&buf[..n]);
            Ok(n)
        }
        fn flush(&mut self) -> io::Result<()> {
            Ok(())
        }
    }

    fn lines(w: &mut Out) -> io::Result<()> {
        for i in 0..10 {
            writeln!(w, "line {i}")?;
        }
        Ok(())
    }

    #[test]
    fn a_closed_pipe_ends_quietly() {
        let mut p = Pipe {
            room: 7,
            kind: io::ErrorKind::BrokenPipe,
            got: Vec::new(),
        };
        assert!(matches!(write_to(&mut p, lines), Err(Failure::Closed)));
        assert_eq!(p.got, b"line 0\n");
    }

    #[test]
    fn other_write_errors_are_named() {
        let mut p = Pipe {
            room: 0,
            kind: io::ErrorKind::StorageFull,
            got: Vec::new(),
        };
        match write_to(&mut p, lines) {
            Err(Failure::Message(m)) => {
                assert!(m.starts_with("cannot write to standard output: "), "{m}")
            }
            _ => panic!("a full disk is an error"),
        }
    }

    #[test]
    fn everything_written_is_ok() {
        let mut p = Pipe {
            room: usize::MAX,
            kind: io::ErrorKind::BrokenPipe,
            got: Vec::new(),
        };
        assert!(write_to(&mut p, lines).is_ok());
        assert_eq!(p.got.iter().filter(|b| **b == b'\n').count(), 10);
    }
}
