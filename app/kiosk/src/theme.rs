//! Touch first and readable in a dim storeroom: large type, 48 px or larger
//! targets, high contrast, no hover-only controls.

use egui::{Color32, RichText, Stroke, Vec2};

/// Smallest side of anything a finger must hit.
pub const TOUCH_PX: f32 = 48.0;

pub const ACCENT: Color32 = Color32::from_rgb(255, 190, 60);
pub const GOOD: Color32 = Color32::from_rgb(90, 200, 110);
pub const BAD: Color32 = Color32::from_rgb(240, 90, 80);
pub const MUTED: Color32 = Color32::from_rgb(150, 150, 150);

/// DejaVu Sans (its licence beside it in `app/assets/`): the fallback for
/// what egui's default fonts lack and transliterations need, such as the
/// determinative ᵈ, subscript numerals ₂ ₃ and ḫ ṣ ṭ.
const FALLBACK_FONT: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");

pub fn apply(ctx: &egui::Context) {
    use egui::epaint::text::{FontInsert, FontPriority, InsertFontFamily};
    ctx.add_font(FontInsert::new(
        "DejaVuSans",
        egui::FontData::from_static(FALLBACK_FONT),
        vec![
            InsertFontFamily {
                family: egui::FontFamily::Proportional,
                priority: FontPriority::Lowest,
            },
            InsertFontFamily {
                family: egui::FontFamily::Monospace,
                priority: FontPriority::Lowest,
            },
        ],
    ));
    ctx.set_theme(egui::Theme::Dark);
    let mut style = (*ctx.global_style()).clone();
    use egui::{FontFamily::Proportional, FontId, TextStyle};
    style.text_styles = [
        (TextStyle::Heading, FontId::new(34.0, Proportional)),
        (TextStyle::Body, FontId::new(22.0, Proportional)),
        (TextStyle::Button, FontId::new(22.0, Proportional)),
        (TextStyle::Small, FontId::new(17.0, Proportional)),
        (
            TextStyle::Monospace,
            FontId::new(19.0, egui::FontFamily::Monospace),
        ),
    ]
    .into();
    style.spacing.interact_size = Vec2::new(TOUCH_PX, TOUCH_PX);
    style.spacing.button_padding = Vec2::new(18.0, 12.0);
    style.spacing.item_spacing = Vec2::new(14.0, 14.0);
    style.spacing.slider_width = 260.0;
    style.spacing.icon_width = 32.0;
    // Solid, wide scroll bars: always shown and big enough for a finger.
    style.spacing.scroll = egui::style::ScrollStyle::solid();
    style.spacing.scroll.bar_width = 28.0;
    style.spacing.scroll.handle_min_length = TOUCH_PX;
    style.visuals.override_text_color = Some(Color32::from_rgb(240, 240, 235));
    style.visuals.widgets.inactive.bg_stroke = Stroke::new(1.5, Color32::from_gray(110));
    style.visuals.selection.bg_fill = Color32::from_rgb(150, 100, 20);
    style.visuals.selection.stroke = Stroke::new(2.0, ACCENT);
    ctx.set_global_style(style);
}

/// The screen's one clear next action.
pub fn primary(ui: &mut egui::Ui, label: &str, enabled: bool) -> egui::Response {
    ui.add_enabled(
        enabled,
        egui::Button::new(
            RichText::new(label)
                .size(26.0)
                .strong()
                .color(Color32::BLACK),
        )
        .fill(ACCENT)
        .min_size(Vec2::new(260.0, 64.0)),
    )
}

/// Any other action.
pub fn button(ui: &mut egui::Ui, label: &str, enabled: bool) -> egui::Response {
    ui.add_enabled(
        enabled,
        egui::Button::new(label).min_size(Vec2::new(120.0, TOUCH_PX + 8.0)),
    )
}

/// A choice among several, as a large toggle.
pub fn choice(ui: &mut egui::Ui, selected: bool, label: &str) -> egui::Response {
    ui.add(egui::Button::selectable(selected, label).min_size(Vec2::new(120.0, TOUCH_PX + 8.0)))
}

/// A section tab: as tall as any target, only as wide as its label.
pub fn tab(ui: &mut egui::Ui, selected: bool, label: &str) -> egui::Response {
    ui.add(egui::Button::selectable(selected, label).min_size(Vec2::new(TOUCH_PX, TOUCH_PX + 4.0)))
}

/// A labelled progress bar with an ETA.
pub fn progress(ui: &mut egui::Ui, stage: &str, done: usize, total: usize, eta_s: Option<f64>) {
    let frac = if total > 0 {
        done as f32 / total as f32
    } else {
        0.0
    };
    let eta = match eta_s {
        Some(s) if s >= 90.0 => format!(", about {:.0} min left", s / 60.0),
        Some(s) => format!(", about {s:.0} s left"),
        None => String::new(),
    };
    ui.label(RichText::new(format!("{stage}: {done} of {total}{eta}")).size(24.0));
    ui.add(
        egui::ProgressBar::new(frac)
            .desired_height(36.0)
            .fill(ACCENT)
            .show_percentage(),
    );
}
