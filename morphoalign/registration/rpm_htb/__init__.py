"""Lian and Zuo's RPM-HTB: branch and bound on convex envelopes of the partial-matching energy, rigid in 3-D
(:mod:`~morphoalign.registration.rpm_htb.rigid`) and similarity or affine in 2-D
(:mod:`~morphoalign.registration.rpm_htb.linear`), with the envelopes they share
(:mod:`~morphoalign.registration.rpm_htb.envelopes`)."""
