"""The paper's evaluation (Sec. IV): safety-guaranteed regions, case studies, the sine table."""
