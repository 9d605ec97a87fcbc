"""Sound bounds: LipSDP, domain Lipschitz bounds by branch and bound, enclosures of the model's
parts, the gradient bound M_r, the data terms delta and e, Theorem 2's condition, and the adaptive
cells of the region checks (each upper or lower bound as docs/design.md section 6 says)."""
