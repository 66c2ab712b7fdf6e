//! Output that never loses data, and error messages that say where.
//!
//! Files are written to a temporary file next to the destination and renamed over it only
//! when complete, so a failed run leaves no partial or truncated file behind and never
//! touches an existing one.

use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::Context;
use tempfile::NamedTempFile;

use crate::plan::PlanError;

/// An input error already rendered as `file:line:col: error: message` plus the line.
#[derive(Debug)]
pub struct InputError(pub String);

impl std::fmt::Display for InputError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for InputError {}

/// `file:line:col: error: message`, the line and a caret under the column.
pub fn render_at(file: &Path, line: u64, column: u32, message: &str, source_line: &str) -> String {
    let gutter = line.to_string().len();
    let caret_pad: String = source_line
        .chars()
        .take(column.saturating_sub(1) as usize)
        .map(|c| if c == '\t' { '\t' } else { ' ' })
        .collect();
    format!(
        "{}:{line}:{column}: error: {message}\n{line} | {source_line}\n{:gutter$} | {caret_pad}^",
        file.display(),
        ""
    )
}

/// Renders a plan error for a file, with the offending line and a caret under the column.
pub fn plan_error(file: &Path, e: PlanError) -> anyhow::Error {
    match e {
        PlanError::Input {
            line,
            column,
            message,
            source_line,
        } => anyhow::Error::new(InputError(render_at(
            file,
            line,
            column,
            &message,
            &source_line,
        ))),
        PlanError::Io(err) => {
            anyhow::Error::new(err).context(format!("reading {}", file.display()))
        }
        PlanError::Sink(msg) => anyhow::anyhow!("{msg}"),
    }
}

/// The message printed for an error: input errors as they are, others as
/// `error: context: cause`.
pub fn render_error(e: &anyhow::Error) -> String {
    if let Some(input) = e.downcast_ref::<InputError>() {
        return input.0.clone();
    }
    format!("error: {e:#}")
}

/// Whether the error is a closed stdout pipe (`… | head`), which is not a failure.
pub fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<io::Error>()
            .is_some_and(|io| io.kind() == io::ErrorKind::BrokenPipe)
    })
}

/// A file that appears at its destination only on [`AtomicFile::commit`].
pub struct AtomicFile {
    tmp: BufWriter<NamedTempFile>,
    dest: PathBuf,
}

impl AtomicFile {
    /// Prepares to write `dest` (a temporary file in the same directory).
    pub fn create(dest: &Path) -> anyhow::Result<AtomicFile> {
        let dir = match dest.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        let name = dest
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "output".into());
        let tmp = tempfile::Builder::new()
            .prefix(&format!(".{name}."))
            .suffix(".tmp")
            .tempfile_in(&dir)
            .with_context(|| format!("cannot create a file in {}", dir.display()))?;
        Ok(AtomicFile {
            tmp: BufWriter::with_capacity(1 << 20, tmp),
            dest: dest.to_path_buf(),
        })
    }

    /// Where the data is until [`AtomicFile::commit`] (flush before reading it).
    pub fn temp_path(&self) -> &Path {
        self.tmp.get_ref().path()
    }

    /// Renames the complete file over the destination.
    pub fn commit(self) -> anyhow::Result<()> {
        let dest = self.dest;
        let tmp = self
            .tmp
            .into_inner()
            .map_err(|e| e.into_error())
            .with_context(|| format!("writing {}", dest.display()))?;
        tmp.as_file()
            .sync_all()
            .with_context(|| format!("writing {}", dest.display()))?;
        let keep_mode = std::fs::metadata(&dest).ok().map(|m| m.permissions());
        tmp.persist(&dest)
            .map_err(|e| e.error)
            .with_context(|| format!("cannot write {}", dest.display()))?;
        match keep_mode {
            Some(perm) => {
                let _ = std::fs::set_permissions(&dest, perm);
            }
            None => {
                // A temporary file is private (0600); a new output is an ordinary file.
                #[cfg(unix)]
                {
                    use std::os::unix::fs::PermissionsExt;
                    let _ = std::fs::set_permissions(&dest, std::fs::Permissions::from_mode(0o644));
                }
            }
        }
        Ok(())
    }
}

impl Write for AtomicFile {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        self.tmp.write(buf)
    }
    fn write_all(&mut self, buf: &[u8]) -> io::Result<()> {
        self.tmp.write_all(buf)
    }
    fn flush(&mut self) -> io::Result<()> {
        self.tmp.flush()
    }
}

/// Opens an input file with a message naming it.
pub fn open_input(path: &Path) -> anyhow::Result<File> {
    use std::io::{Read, Seek};
    let mut f = File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    // Binary G-code (libbgcode: a file header starting with the magic "GCDE") is not text:
    // read as G-code it would plan nothing and "shape" into nothing.
    let mut magic = [0u8; 4];
    let got = f.read(&mut magic).unwrap_or(0);
    if got == 4 && &magic == b"GCDE" {
        anyhow::bail!(
            "{}: this is binary G-code (.bgcode, it starts with \"GCDE\"), which this tool does not read: \
             in PrusaSlicer 2.7 or later turn off Printer Settings → General → Firmware → \"Supports binary G-code\" \
             (binary_gcode = 0) and export the text .gcode again; nothing was written",
            path.display()
        );
    }
    f.rewind()
        .with_context(|| format!("cannot read {}", path.display()))?;
    Ok(f)
}

/// Refuses an output path that is the input file.
pub fn ensure_not_input(output: &Path, input: &Path) -> anyhow::Result<()> {
    let same = match (std::fs::canonicalize(output), std::fs::canonicalize(input)) {
        (Ok(a), Ok(b)) => a == b,
        _ => false,
    };
    if same {
        anyhow::bail!(
            "refusing to write {} over the input file (use a different output path)",
            output.display()
        );
    }
    Ok(())
}

/// Writes `text` plus a newline to stdout, or atomically to a file when `path` is not `-`.
pub fn write_text(path: &Path, text: &str) -> anyhow::Result<()> {
    if path == Path::new("-") {
        let mut out = io::stdout().lock();
        out.write_all(text.as_bytes())?;
        out.write_all(b"\n")?;
        out.flush()?;
        Ok(())
    } else {
        let mut f = AtomicFile::create(path)?;
        f.write_all(text.as_bytes())?;
        f.write_all(b"\n")?;
        f.commit()
    }
}

/// Refuses a report path that is the input or looks like G-code (`--json A.gcode B.gcode`
/// would otherwise write JSON over a G-code file).
pub fn ensure_report_path(path: &Path, input: &Path) -> anyhow::Result<()> {
    if path == Path::new("-") {
        return Ok(());
    }
    ensure_not_input(path, input)?;
    let ext = path
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    if matches!(ext.as_str(), "gcode" | "gco" | "g" | "nc") {
        anyhow::bail!(
            "refusing to write a JSON report to {}, which looks like G-code (give the input first, then --json)",
            path.display()
        );
    }
    Ok(())
}
