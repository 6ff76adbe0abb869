//! Several datasets as one: their episodes in order, for training one policy on several recordings (e.g.
//! one demo file per task). The datasets must agree on the features (names, kinds, shapes, in order) and the
//! frame rate.

use std::ops::Range;
use std::sync::Arc;

use maq::Feature;

use crate::{no_episode, Episode, EpisodeDataset, Error, FrameValues, Result};

pub struct ConcatDataset {
    parts: Vec<Arc<dyn EpisodeDataset>>,
    /// Cumulative episode counts: part `i` holds episodes `offsets[i]..offsets[i + 1]`.
    offsets: Vec<usize>,
}

impl ConcatDataset {
    /// `parts` with a name each (its path) for the error naming the one that differs.
    pub fn new(parts: Vec<(String, Arc<dyn EpisodeDataset>)>) -> Result<Self> {
        let Some((first_name, first)) = parts.first() else {
            return Err(Error::Invalid("no datasets to concatenate".into()));
        };
        for (name, part) in &parts[1..] {
            if part.features() != first.features() {
                return Err(Error::Invalid(format!(
                    "{name} has the features {}, but {first_name} has {}: datasets trained on together need the same features",
                    describe(part.features()),
                    describe(first.features())
                )));
            }
            if part.fps() != first.fps() {
                return Err(Error::Invalid(format!("{name} is recorded at {} fps, {first_name} at {} fps", part.fps(), first.fps())));
            }
        }
        let mut offsets = vec![0];
        for (_, part) in &parts {
            offsets.push(offsets.last().copied().unwrap_or(0) + part.num_episodes());
        }
        Ok(Self { parts: parts.into_iter().map(|(_, p)| p).collect(), offsets })
    }
}

impl ConcatDataset {
    /// The part holding episode `index`, and the episode's index there.
    fn locate(&self, index: usize) -> Result<(&dyn EpisodeDataset, usize)> {
        if index >= self.num_episodes() {
            return Err(no_episode(index, self.num_episodes()));
        }
        let part = self.offsets.partition_point(|&o| o <= index) - 1;
        Ok((self.parts[part].as_ref(), index - self.offsets[part]))
    }
}

fn describe(features: &[Feature]) -> String {
    let items: Vec<String> = features.iter().map(|f| format!("{} {:?} {:?}", f.name, f.kind, f.shape)).collect();
    format!("[{}]", items.join(", "))
}

impl EpisodeDataset for ConcatDataset {
    fn features(&self) -> &[Feature] {
        self.parts[0].features()
    }

    fn fps(&self) -> f64 {
        self.parts[0].fps()
    }

    fn num_episodes(&self) -> usize {
        self.offsets.last().copied().unwrap_or(0)
    }

    fn episode(&self, index: usize) -> Result<Arc<Episode>> {
        let (part, index) = self.locate(index)?;
        part.episode(index)
    }

    fn episode_frames(&self, index: usize) -> Result<usize> {
        let (part, index) = self.locate(index)?;
        part.episode_frames(index)
    }

    fn episode_task(&self, index: usize) -> Result<Option<String>> {
        let (part, index) = self.locate(index)?;
        part.episode_task(index)
    }

    fn feature_frames(&self, index: usize, feature: usize, frames: Range<usize>) -> Result<FrameValues> {
        let (part, index) = self.locate(index)?;
        part.feature_frames(index, feature, frames)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{FrameValues, InMemoryDataset};
    use maq::FeatureKind;

    fn dataset(episodes: usize, action_dim: usize, fps: f64) -> Arc<dyn EpisodeDataset> {
        let features = vec![Feature { name: "action".into(), kind: FeatureKind::Action, shape: vec![action_dim] }];
        let eps = (0..episodes)
            .map(|e| Episode {
                frames: 2,
                task: Some(format!("task {e}")),
                stages: None,
                values: vec![("action".into(), FrameValues::F32(vec![e as f32; 2 * action_dim]))],
            })
            .collect();
        Arc::new(InMemoryDataset::new(features, fps, eps).unwrap())
    }

    #[test]
    fn episodes_follow_in_order_and_mismatches_are_named() {
        let joint = ConcatDataset::new(vec![("a".into(), dataset(2, 3, 50.0)), ("b".into(), dataset(3, 3, 50.0))]).unwrap();
        assert_eq!(joint.num_episodes(), 5);
        let firsts: Vec<f32> = (0..5)
            .map(|i| match &joint.episode(i).unwrap().values[0].1 {
                FrameValues::F32(v) => v[0],
                FrameValues::U8(_) => unreachable!("f32 actions"),
            })
            .collect();
        assert_eq!(firsts, [0.0, 1.0, 0.0, 1.0, 2.0]);
        assert!(joint.episode(5).is_err());
        let e =
            ConcatDataset::new(vec![("a".into(), dataset(1, 3, 50.0)), ("b.mcap".into(), dataset(1, 4, 50.0))]).err().unwrap().to_string();
        assert!(e.contains("b.mcap") && e.contains("[4]"), "{e}");
        let e = ConcatDataset::new(vec![("a".into(), dataset(1, 3, 50.0)), ("b".into(), dataset(1, 3, 30.0))]).err().unwrap().to_string();
        assert!(e.contains("30 fps"), "{e}");
    }
}
