"""Evaluation of the reconstruction stage: `cha bench recon` (bench) on synthetic subjects and on the
real Vlasic samba scans (samba)."""
