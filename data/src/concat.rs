//! Several datasets as one: their episodes in order, for training one policy on several recordings (e.g.
//! one demo file per task). The datasets must agree on the features (names, kinds, shapes, in order) and the
//! frame rate.

use std::ops::Range;
use std::sync::Arc;

use maq::Feature;

use crate::{no_episode, Episode, EpisodeDataset, Error, FrameValues, Result, SampleRead, SampleValues};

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
        let part = self.part_of(index)?;
        Ok((self.parts[part].as_ref(), index - self.offsets[part]))
    }

    /// The index of the part holding episode `index`.
    fn part_of(&self, index: usize) -> Result<usize> {
        if index >= self.num_episodes() {
            return Err(no_episode(index, self.num_episodes()));
        }
        Ok(self.offsets.partition_point(|&o| o <= index) - 1)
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

    fn read_samples(&self, samples: &[SampleRead]) -> Result<Vec<SampleValues>> {
        // Each part reads its samples together (a video part decodes them with one process).
        let parts = samples.iter().map(|s| self.part_of(s.episode)).collect::<Result<Vec<usize>>>()?;
        let mut read: Vec<Option<SampleValues>> = vec![None; samples.len()];
        for (p, part) in self.parts.iter().enumerate() {
            let mine: Vec<usize> = (0..samples.len()).filter(|&k| parts[k] == p).collect();
            if mine.is_empty() {
                continue;
            }
            let local: Vec<SampleRead> = mine
                .iter()
                .map(|&k| SampleRead { episode: samples[k].episode - self.offsets[p], frames: samples[k].frames.clone() })
                .collect();
            let values = part.read_samples(&local)?;
            if values.len() != mine.len() {
                return Err(Error::Invalid(format!("part {p} of the datasets read {} samples of {}", values.len(), mine.len())));
            }
            for (k, v) in mine.into_iter().zip(values) {
                read[k] = Some(v);
            }
        }
        Ok(read.into_iter().map(|v| v.expect("every sample is in a part")).collect())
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

    #[test]
    fn samples_read_together_come_back_in_order_from_their_parts() {
        let joint = ConcatDataset::new(vec![("a".into(), dataset(2, 3, 50.0)), ("b".into(), dataset(3, 3, 50.0))]).unwrap();
        // The helper datasets' one feature, at one frame.
        let at = |episode: usize, frame: usize| SampleRead { episode, frames: std::iter::once(frame..frame + 1).collect() };
        let reads: Vec<SampleRead> = [4, 0, 2, 1, 4].iter().map(|&e| at(e, 1)).collect();
        let got = joint.read_samples(&reads).unwrap();
        let tasks: Vec<Option<String>> = got.iter().map(|s| s.task.clone()).collect();
        let want = ["task 2", "task 0", "task 0", "task 1", "task 2"].map(|t| Some(t.to_string()));
        assert_eq!(tasks, want);
        for (read, sample) in reads.iter().zip(&got) {
            assert_eq!(sample.values, [joint.feature_frames(read.episode, 0, 1..2).unwrap()]);
        }
        let past = joint.read_samples(&[at(5, 0)]).unwrap_err().to_string();
        assert!(past.contains("no episode 5"), "{past}");
    }
}
