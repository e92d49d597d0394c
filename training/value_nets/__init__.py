"""Value networks: training on the Nash data set, accuracy and the closed-loop check."""
