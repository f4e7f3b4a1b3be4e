//! Statistics over training seeds, against cases worked out by hand.

use usg_sim::aggregate::{
    BOOTSTRAP_REPS, bootstrap_ci, bootstrap_diff_ci, iqm, median, probability_of_improvement, worst,
};

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-12
}

#[test]
fn worst_median_and_interquartile_mean_of_five_and_eight_seeds() {
    let five = [0.9, 0.1, 0.6, 0.5, 0.7];
    assert!(close(worst(&five), 0.1));
    assert!(close(median(&five), 0.6));
    // ⌊5/4⌋ = 1 cut from each end: (0.5 + 0.6 + 0.7) / 3.
    assert!(close(iqm(&five), 0.6));
    let eight = [0.8, 0.1, 0.7, 0.2, 0.6, 0.3, 0.5, 0.4];
    assert!(close(median(&eight), 0.45));
    // Two cut from each end: (0.3 + 0.4 + 0.5 + 0.6) / 4.
    assert!(close(iqm(&eight), 0.45));
    // One outlier moves the mean, not the IQM.
    let skewed = [0.0, 0.5, 0.5, 0.5, 0.5];
    assert!(close(iqm(&skewed), 0.5));
    // Under four seeds nothing is cut.
    assert!(close(iqm(&[0.2, 0.4]), 0.3));
    assert!(iqm(&[]).is_nan() && median(&[]).is_nan() && worst(&[]).is_nan());
}

#[test]
fn the_bootstrap_interval_spans_what_resampling_with_replacement_can_reach() {
    // Three seeds: 27 equally likely resamples; the lowest mean, 0 (all three draws the
    // 0.0 seed), and the highest, 0.9, each have probability 1/27 > 2.5%, so they are the
    // interval's ends exactly.
    let ci = bootstrap_ci(&[&[0.0, 0.3, 0.9]], iqm, BOOTSTRAP_REPS);
    assert!(close(ci[0], 0.0) && close(ci[1], 0.9), "{ci:?}");
    let ci = bootstrap_ci(&[&[0.4; 5]], iqm, BOOTSTRAP_REPS);
    assert!(close(ci[0], 0.4) && close(ci[1], 0.4), "{ci:?}");
    // The same scores give the same interval every time.
    let x = [0.1, 0.5, 0.55, 0.6, 0.76];
    assert_eq!(
        bootstrap_ci(&[&x], iqm, 2000),
        bootstrap_ci(&[&x], iqm, 2000)
    );
    assert!(bootstrap_ci(&[&[]], iqm, 100)[0].is_nan());
}

#[test]
fn the_bootstrap_is_stratified_by_task() {
    // Every stratified resample keeps four runs of each task: its mean is always 0.5.
    // Resampling the eight runs as one pool would spread it over [0.125, 0.875].
    let ci = bootstrap_ci(
        &[&[0.0; 4], &[1.0; 4]],
        |x| x.iter().sum::<f64>() / 8.0,
        5000,
    );
    assert!(close(ci[0], 0.5) && close(ci[1], 0.5), "{ci:?}");
    let pooled = bootstrap_ci(
        &[&[0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0]],
        |x| x.iter().sum::<f64>() / 8.0,
        5000,
    );
    assert!(pooled[0] < 0.3 && pooled[1] > 0.7, "{pooled:?}");
}

#[test]
fn a_difference_of_two_recipes_and_the_probability_of_improvement() {
    let ci = bootstrap_diff_ci(&[&[0.7; 3]], &[&[0.2; 4]], iqm, 1000);
    assert!(close(ci[0], 0.5) && close(ci[1], 0.5), "{ci:?}");
    // Recipe a's seeds all above b's: the difference's interval excludes 0.
    let a = [0.6, 0.65, 0.7, 0.72, 0.8];
    let b = [0.1, 0.3, 0.4, 0.45, 0.5];
    let ci = bootstrap_diff_ci(&[&a], &[&b], iqm, BOOTSTRAP_REPS);
    assert!(ci[0] > 0.0 && ci[0] < iqm(&a) - iqm(&b) && ci[1] > iqm(&a) - iqm(&b));
    // (0.5 vs 0.5) half, (0.5 vs 0.6) none, 0.7 beats both: 2.5 of 4 pairs.
    assert!(close(
        probability_of_improvement(&[0.5, 0.7], &[0.5, 0.6]),
        0.625
    ));
}
