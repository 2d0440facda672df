//! Terminal progress: a bar on stderr when it is a terminal, nothing otherwise.

use std::sync::Mutex;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// Draws `(stage, done, total)` updates from processing as one bar.
#[derive(Debug)]
pub struct Bar {
    bar: ProgressBar,
    stage: Mutex<String>,
}

impl Bar {
    #[must_use]
    pub fn new(quiet: bool) -> Self {
        let target = if quiet {
            ProgressDrawTarget::hidden()
        } else {
            // Hidden by indicatif when stderr is not a terminal.
            ProgressDrawTarget::stderr()
        };
        let bar = ProgressBar::with_draw_target(Some(0), target);
        if let Ok(style) =
            ProgressStyle::with_template("{prefix:>11} [{bar:40}] {pos}/{len} {elapsed}, ETA {eta}")
        {
            bar.set_style(style.progress_chars("=> "));
        }
        Self {
            bar,
            stage: Mutex::new(String::new()),
        }
    }

    /// The callback to hand to `processing::Progress::new`.
    pub fn update(&self, stage: &str, done: usize, total: usize) {
        if let Ok(mut s) = self.stage.lock() {
            if *s != stage {
                *s = stage.to_owned();
                self.bar.set_prefix(stage.to_owned());
                self.bar.set_length(total as u64);
            }
        }
        self.bar.set_position(done as u64);
    }

    /// Prints a line on stderr without tearing the bar.
    pub fn println(&self, line: &str) {
        self.bar.suspend(|| eprintln!("{line}"));
    }

    pub fn finish(&self) {
        self.bar.finish_and_clear();
    }
}

/// The CLI's progress for a pipeline run: the bar, cleared once the solve
/// is over (the writes that follow report nothing).
impl wedgelight_core::pipeline::ProgressSink for Bar {
    fn update(&self, stage: &str, done: usize, total: usize) {
        Bar::update(self, stage, done, total);
    }

    fn solved(&self) {
        self.finish();
    }

    fn note(&self, line: &str) {
        self.println(line);
    }
}
