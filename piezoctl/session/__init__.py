"""Hardware sessions (`piezoctl track`): the supervisor, the real-time loop and its set-up."""
