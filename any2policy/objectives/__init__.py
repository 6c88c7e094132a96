"""Training objectives shared by the trainer: behaviour cloning (`bc`), TSAR (`tsar`), CSF (`csf`).

Each objective shows its loss in one readable function with the paper's symbols and returns
`(loss, metrics)`; the trainer (`any2policy.train`) does the stepping.
"""
