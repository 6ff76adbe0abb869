//! The top camera: an orthographic view of the table, objects and grippers drawn lowest first, each
//! brighter the higher it is (so a lifted object reads differently from one on the table), grippers as two
//! fingers that grow with height and close in with the gripper, so a held object stays visible between them.

use super::{Env, GRASP_THRESHOLD};

/// The table area the camera sees (where objects and meeting points lie): x to the image's width, y to
/// its height.
pub const VIEW_X: [f64; 2] = [-0.35, 0.35];
pub const VIEW_Y: [f64; 2] = [-0.25, 0.25];
const TABLE: [u8; 3] = [186, 170, 140];
const GRIPPER_COLORS: [[u8; 3]; 2] = [[40, 170, 70], [240, 200, 40]];

struct Canvas {
    h: usize,
    w: usize,
    /// CHW RGB.
    pixels: Vec<u8>,
}

impl Canvas {
    fn column(&self, x: f64) -> f64 {
        (x - VIEW_X[0]) / (VIEW_X[1] - VIEW_X[0]) * self.w as f64
    }

    fn row(&self, y: f64) -> f64 {
        (VIEW_Y[1] - y) / (VIEW_Y[1] - VIEW_Y[0]) * self.h as f64
    }

    /// Fills the world-space rectangle `center ± half` (x, y).
    fn fill(&mut self, center: [f64; 2], half: [f64; 2], color: [u8; 3]) {
        let (c0, c1) = (self.column(center[0] - half[0]), self.column(center[0] + half[0]));
        let (r0, r1) = (self.row(center[1] + half[1]), self.row(center[1] - half[1]));
        // At least one pixel, so that small objects never vanish.
        let span = |a: f64, b: f64, n: usize| {
            let lo = a.round().clamp(0.0, n as f64) as usize;
            let hi = (b.round().max(a.round() + 1.0)).clamp(0.0, n as f64) as usize;
            lo..hi
        };
        let plane = self.h * self.w;
        for r in span(r0, r1, self.h) {
            for c in span(c0, c1, self.w) {
                for (ch, v) in color.iter().enumerate() {
                    self.pixels[ch * plane + r * self.w + c] = *v;
                }
            }
        }
    }
}

fn lit(color: [u8; 3], z: f64) -> [u8; 3] {
    let gain = 0.7 + 1.5 * z.clamp(0.0, 0.3);
    color.map(|c| (c as f64 * gain).min(255.0) as u8)
}

/// Renders `env` from above into a CHW RGB image of `h × w`.
pub fn top_camera(env: &Env, h: usize, w: usize) -> Vec<u8> {
    let mut canvas = Canvas { h, w, pixels: vec![0; 3 * h * w] };
    canvas.fill([0.0, 0.0], [1.0, 1.0], TABLE);
    enum Item {
        Body(usize),
        Gripper(usize),
    }
    let mut items: Vec<(f64, Item)> = env.bodies.iter().enumerate().map(|(i, b)| (b.pos[2], Item::Body(i))).collect();
    items.extend(env.arms.iter().enumerate().map(|(a, arm)| (arm.pos[2], Item::Gripper(a))));
    items.sort_by(|x, y| x.0.total_cmp(&y.0));
    for (z, item) in items {
        match item {
            Item::Body(i) => {
                let b = &env.bodies[i];
                canvas.fill([b.pos[0], b.pos[1]], [b.half[0], b.half[1]], lit(b.color, z));
            }
            Item::Gripper(a) => {
                let arm = &env.arms[a];
                let half = 0.012 + 0.03 * arm.pos[2].clamp(0.0, 0.4);
                let color = lit(GRIPPER_COLORS[a], z);
                let center = [arm.pos[0], arm.pos[1]];
                // Two fingers either side along y; closed ones (dark tips) sit close together.
                let spread = half * (0.35 + 0.65 * arm.grip.clamp(0.0, 1.0));
                let finger = [half, half * 0.25];
                let color = if arm.grip < GRASP_THRESHOLD { color.map(|c| c / 2) } else { color };
                canvas.fill([center[0], center[1] + spread], finger, color);
                canvas.fill([center[0], center[1] - spread], finger, color);
            }
        }
    }
    canvas.pixels
}

#[cfg(test)]
mod tests {
    use super::super::{Env, Task};

    #[test]
    fn the_camera_sees_the_objects_and_grippers() {
        let env = Env::new(Task::Insertion, 2, Some((64, 80)));
        let image = env.observation().image.expect("rendered");
        assert_eq!(image.len(), 3 * 64 * 80);
        let plane = 64 * 80;
        let colors: std::collections::HashSet<[u8; 3]> = (0..plane).map(|p| [image[p], image[plane + p], image[2 * plane + p]]).collect();
        assert!(colors.len() >= 5, "table, peg, socket and two grippers: {colors:?}");
        // The socket (blue) is drawn where it lies.
        let s = env.bodies[1].pos;
        let c = ((s[0] - super::VIEW_X[0]) / (super::VIEW_X[1] - super::VIEW_X[0]) * 80.0) as usize;
        let r = ((super::VIEW_Y[1] - s[1]) / (super::VIEW_Y[1] - super::VIEW_Y[0]) * 64.0) as usize;
        let px = [image[r * 80 + c], image[plane + r * 80 + c], image[2 * plane + r * 80 + c]];
        assert!(px[2] > px[0] + 60, "socket pixel {px:?}");
        // Deterministic.
        assert_eq!(Env::new(Task::Insertion, 2, Some((64, 80))).observation().image.unwrap(), image);
    }
}
