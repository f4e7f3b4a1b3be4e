//! What the policy tests share.

use burn::tensor::Tensor;
use usg_policy::tensor_vec;

/// The parameters `online` should have so that a soft update visibly moves every one of a
/// target's: its own, shifted by 0.5 (so that biases, zero at init, differ as well).
pub fn shifted(params: Vec<Tensor<3>>) -> Vec<Tensor<3>> {
    params.into_iter().map(|t| t.add_scalar(0.5)).collect()
}

/// Every parameter's values, read out (so a later update cannot touch them).
pub fn values(params: &[Tensor<3>]) -> Vec<Vec<f32>> {
    params.iter().map(tensor_vec).collect()
}

/// Checks that a soft update by `tau` moved every value of every parameter from `before`
/// towards `online` by `tau` of the way (`after`, within `tol`), where the two started apart;
/// `what` names the network in messages.
pub fn moved_by_tau(
    what: &str,
    before: &[Vec<f32>],
    online: &[Vec<f32>],
    after: &[Vec<f32>],
    tau: f32,
    tol: f32,
) {
    assert_eq!(after.len(), before.len(), "{what}: parameter count");
    for (p, ((b, o), a)) in before.iter().zip(online).zip(after).enumerate() {
        assert_eq!(a.len(), b.len());
        assert!(
            b != o,
            "{what} parameter {p}: target and online start apart"
        );
        for k in 0..b.len() {
            let want = (1.0 - tau) * b[k] + tau * o[k];
            assert!(
                (a[k] - want).abs() < tol,
                "{what} parameter {p}, value {k}: {} is not (1 − {tau})·{} + {tau}·{}",
                a[k],
                b[k],
                o[k]
            );
        }
    }
}
