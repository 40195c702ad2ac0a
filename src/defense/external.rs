//! An external paraphraser: a command that reads the prompt on stdin and writes its rewrite on
//! stdout, killed after a timeout. How a user plugs in a language model.

use super::DefenseError;
use std::io::{Read, Write};
use std::os::unix::process::CommandExt;
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// Runs `argv` with `prompt` on stdin; the trimmed stdout is the rewrite. The command runs in
/// a process group of its own, and `timeout` bounds everything: the command, anything it
/// started, and the reading of its output (a background child that keeps stdout open cannot
/// hold the run). When it returns, whatever is left of the group is killed.
pub fn paraphrase(
    argv: &[String],
    prompt: &str,
    timeout: Duration,
) -> Result<String, DefenseError> {
    let (exe, args) = argv
        .split_first()
        .ok_or_else(|| DefenseError::Config("external: `command` is empty".into()))?;
    let shown = argv.join(" ");
    let fail = |message: String| DefenseError::External {
        command: shown.clone(),
        message,
    };
    let mut child = Command::new(exe)
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .process_group(0)
        .spawn()
        .map_err(|e| fail(format!("cannot start: {e}")))?;
    let group = Group(child.id());
    // Feed stdin and drain the pipes on threads: a child blocked on a full pipe would
    // otherwise look like a hang.
    let mut stdin = child.stdin.take().expect("piped");
    let input = prompt.as_bytes().to_vec();
    std::thread::spawn(move || {
        let _ = stdin.write_all(&input); // a command that ignores stdin may close it early
    });
    let (tx, rx) = mpsc::channel();
    let drain = |mut r: Box<dyn Read + Send>, which: u8| {
        let tx = tx.clone();
        std::thread::spawn(move || {
            let mut v = Vec::new();
            let _ = r.read_to_end(&mut v);
            let _ = tx.send((which, v));
        });
    };
    drain(Box::new(child.stdout.take().expect("piped")), 0);
    drain(Box::new(child.stderr.take().expect("piped")), 1);
    let deadline = Instant::now() + timeout;
    let timed_out = || DefenseError::Timeout {
        command: shown.clone(),
        seconds: timeout.as_secs_f64(),
    };
    let status = loop {
        match child.try_wait().map_err(|e| fail(e.to_string()))? {
            Some(s) => break s,
            None if Instant::now() >= deadline => {
                drop(group);
                let _ = child.wait();
                return Err(timed_out());
            }
            None => std::thread::sleep(Duration::from_millis(5)),
        }
    };
    let (mut out, mut err) = (None, None);
    while out.is_none() || err.is_none() {
        let left = deadline.saturating_duration_since(Instant::now());
        match rx.recv_timeout(left) {
            Ok((0, v)) => out = Some(v),
            Ok((_, v)) => err = Some(v),
            Err(_) => return Err(timed_out()), // `group` drops: its members are killed
        }
    }
    drop(group);
    let (out, err) = (out.unwrap_or_default(), err.unwrap_or_default());
    if !status.success() {
        let stderr = String::from_utf8_lossy(&err).trim().to_string();
        return Err(fail(format!(
            "exited with {status}{}",
            if stderr.is_empty() {
                String::new()
            } else {
                format!(": {stderr}")
            }
        )));
    }
    let text = String::from_utf8(out).map_err(|_| fail("stdout is not UTF-8".into()))?;
    Ok(text.trim().to_string())
}

/// A child's process group, killed when dropped.
struct Group(u32);

impl Drop for Group {
    fn drop(&mut self) {
        if let Ok(pid) = libc::pid_t::try_from(self.0) {
            // SAFETY: kill(2) takes plain integers; a group that is gone gives ESRCH.
            unsafe {
                libc::kill(-pid, libc::SIGKILL);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn argv(s: &[&str]) -> Vec<String> {
        s.iter().map(|x| x.to_string()).collect()
    }

    #[test]
    fn the_rewrite_is_stdout() {
        let out = paraphrase(
            &argv(&["tr", "a-z", "A-Z"]),
            "put it\n",
            Duration::from_secs(5),
        );
        assert_eq!(out.unwrap(), "PUT IT");
    }

    #[test]
    fn a_failing_command_is_a_clear_error() {
        let e = paraphrase(&argv(&["false"]), "x", Duration::from_secs(5)).unwrap_err();
        assert!(matches!(e, DefenseError::External { .. }), "{e}");
        assert!(
            e.to_string().contains("`false`") && e.to_string().contains("exit"),
            "{e}"
        );
    }

    #[test]
    fn a_slow_command_times_out() {
        let t0 = Instant::now();
        let e = paraphrase(&argv(&["sleep", "5"]), "x", Duration::from_secs(1)).unwrap_err();
        assert!(matches!(e, DefenseError::Timeout { .. }), "{e}");
        assert!(e.to_string().contains("timed out after 1 s"), "{e}");
        assert!(t0.elapsed() < Duration::from_secs(4));
    }

    #[test]
    fn a_background_child_cannot_outlive_the_timeout() {
        // `sh` exits at once, its background `sleep` keeps stdout open: reading the output is
        // bounded too, and the sleeper is killed with its group.
        let t0 = Instant::now();
        let e = paraphrase(
            &argv(&["sh", "-c", "sleep 15 & echo rewritten"]),
            "x",
            Duration::from_secs(1),
        )
        .unwrap_err();
        assert!(matches!(e, DefenseError::Timeout { .. }), "{e}");
        assert!(t0.elapsed() < Duration::from_secs(5), "{:?}", t0.elapsed());
    }

    #[test]
    fn a_timeout_kills_the_whole_group() {
        let dir = tempfile::tempdir().unwrap();
        let mark = dir.path().join("survived");
        let script = format!("(sleep 2; touch {}) & sleep 30", mark.display());
        let e = paraphrase(
            &argv(&["sh", "-c", &script]),
            "x",
            Duration::from_millis(300),
        );
        assert!(matches!(e, Err(DefenseError::Timeout { .. })));
        std::thread::sleep(Duration::from_secs(3));
        assert!(
            !mark.exists(),
            "a grandchild of the timed-out command kept running"
        );
    }

    #[test]
    fn a_missing_command_is_a_clear_error() {
        let e = paraphrase(
            &argv(&["/nonexistent/paraphraser"]),
            "x",
            Duration::from_secs(1),
        );
        assert!(e.unwrap_err().to_string().contains("cannot start"));
    }
}
