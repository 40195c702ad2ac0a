//! An external paraphraser: a command that reads the prompt on stdin and writes its rewrite on
//! stdout, killed after a timeout. How a user plugs in a language model.

use super::DefenseError;
use std::io::{Read, Write};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Runs `argv` with `prompt` on stdin; the trimmed stdout is the rewrite.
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
        .spawn()
        .map_err(|e| fail(format!("cannot start: {e}")))?;
    // Feed stdin and drain the pipes on threads: a child blocked on a full pipe would
    // otherwise look like a hang.
    let mut stdin = child.stdin.take().expect("piped");
    let input = prompt.as_bytes().to_vec();
    let writer = std::thread::spawn(move || {
        let _ = stdin.write_all(&input); // a command that ignores stdin may close it early
    });
    let drain = |mut r: Box<dyn Read + Send>| {
        std::thread::spawn(move || {
            let mut v = Vec::new();
            let _ = r.read_to_end(&mut v);
            v
        })
    };
    let out = drain(Box::new(child.stdout.take().expect("piped")));
    let err = drain(Box::new(child.stderr.take().expect("piped")));
    let t0 = Instant::now();
    let status = loop {
        match child.try_wait().map_err(|e| fail(e.to_string()))? {
            Some(s) => break s,
            None if t0.elapsed() >= timeout => {
                let _ = child.kill();
                let _ = child.wait();
                return Err(DefenseError::Timeout {
                    command: shown,
                    seconds: timeout.as_secs_f64(),
                });
            }
            None => std::thread::sleep(Duration::from_millis(5)),
        }
    };
    let _ = writer.join();
    let out = out.join().unwrap_or_default();
    let err = err.join().unwrap_or_default();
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
    fn a_missing_command_is_a_clear_error() {
        let e = paraphrase(
            &argv(&["/nonexistent/paraphraser"]),
            "x",
            Duration::from_secs(1),
        );
        assert!(e.unwrap_err().to_string().contains("cannot start"));
    }
}
